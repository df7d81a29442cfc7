"""Rollout workers: the Ray actors that step ManiSkill with the newest policy weights and push
segments to the rollout queue (the collection itself is `structrl.rollout`)."""
