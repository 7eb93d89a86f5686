"""The planner service; see README.md in this folder."""
