"""perception stage (arrives with its issue)."""
