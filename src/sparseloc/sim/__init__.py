"""sim stage (arrives with its issue)."""
