"""AgentVLN services: one sub-package per process (``services/<name>/`` -> ``agentvln.services.<name>``)."""
