"""Multi-agent PPO: PeMN's decomposed critic and the IPPO, MAPPO and MFPO baselines."""
