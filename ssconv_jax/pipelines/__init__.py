"""End-to-end pipelines (data -> training -> evaluation -> prediction) behind the CLI commands."""
