"""sim service."""
