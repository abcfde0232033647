"""The fuzz campaign (`qspm fuzz`): tooling against a running stack. No service imports it."""
