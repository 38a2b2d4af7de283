"""Ground-station command-line interface."""
