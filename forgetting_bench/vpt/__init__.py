"""VPT-style pre-training (SPEC §3.4; issue 14): an inverse dynamics model that pseudo-labels
observation-only trajectories for behavioural cloning of a foundation policy."""
