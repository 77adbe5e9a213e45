"""evaluation stage (arrives with its issue)."""
