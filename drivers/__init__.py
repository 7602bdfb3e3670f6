"""Device roles as protocols, their real implementations, and the registry that picks one."""
