"""The physician's browser UI, served by the daemon."""
