"""Fine-tuning Qwen2.5-VL on AgentVLN-Instruct (vision encoder frozen), for the brain's transformers backend."""
