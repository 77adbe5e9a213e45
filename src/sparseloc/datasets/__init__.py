"""Dataset readers: Lyft L5 perception-format drive sequences, BDD100K perception sets, odometry
(and its noise model, and its emulation for a drive without any).

Every reader returns the same small dataclasses (:class:`Sequence`, :class:`Odometry`,
:class:`BddSample`) whatever the data's origin, real or simulated; bad input raises
:class:`sparseloc.errors.InputError` naming the file.
"""

from .bdd100k import Bdd100kSet, BddSample
from .lyft import list_scenes, read_lyft_sequence
from .motion import emulate_odometry, integrate, sequence_odometry, step_sigmas
from .odometry import read_odometry, read_odometry_model, write_odometry
from .sequence import Odometry, OdometryModel, Sequence

__all__ = [
    "Sequence", "Odometry", "read_lyft_sequence", "list_scenes", "read_odometry",
    "read_odometry_model", "write_odometry", "Bdd100kSet", "BddSample", "OdometryModel",
    "emulate_odometry", "integrate", "sequence_odometry", "step_sigmas",
]
