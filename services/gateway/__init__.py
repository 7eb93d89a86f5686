"""The gateway service; see README.md in this folder."""
