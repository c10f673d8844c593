"""Environments over the narrow-road scenario: a PettingZoo ParallelEnv on the batched engine
(``narrow_road_v0``) and a highway-env environment (``highway``), the reference."""
