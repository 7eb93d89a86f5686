"""The perception service; see README.md in this folder."""
