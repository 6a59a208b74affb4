"""Skill-composition trajectory CVAE (TorchRL): modules, objectives and their shared TensorDict keys."""
