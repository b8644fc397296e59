"""softstewart services: one package per process, plus the CLI and the in-process trainer."""
