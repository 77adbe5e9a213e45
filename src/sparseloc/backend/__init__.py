"""backend stage (arrives with its issue)."""
