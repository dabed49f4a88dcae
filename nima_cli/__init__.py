"""nima_cli."""
