"""viz: rerun logging and blueprint, the live pipeline thread, progress/status, and the CLI."""
