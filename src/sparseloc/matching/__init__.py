"""matching stage (arrives with its issue)."""
