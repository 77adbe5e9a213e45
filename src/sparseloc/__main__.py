"""``python -m sparseloc``: the command-line interface (also what ``torchrun -m sparseloc`` runs)."""

from .cli import main

if __name__ == "__main__":  # pragma: no cover
    main(prog_name="sparseloc")
