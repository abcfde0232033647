"""schemas: see README.md (filled by later issues)."""
