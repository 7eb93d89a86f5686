"""AgentVLN-Instruct: expert rollouts in the simulator written as schema v3, validation, audit, export."""
