"""The sim service; see README.md in this folder."""
