"""The core: nets, objectives, samplers, the policy, data and configs (no MuJoCo)."""
