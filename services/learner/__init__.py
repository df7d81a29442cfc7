"""Learners: the PPO update loop (and later AWAC); the math comes from structrl.algos."""
