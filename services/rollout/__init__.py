"""Rollout workers: step ManiSkill with the newest policy weights, push chunk-transition segments."""
