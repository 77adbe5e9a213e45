"""datasets stage (arrives with its issue)."""
