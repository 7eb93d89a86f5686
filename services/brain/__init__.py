"""The brain service; see README.md in this folder."""
