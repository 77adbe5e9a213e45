"""costmap stage (arrives with its issue)."""
