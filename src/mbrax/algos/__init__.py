"""Algorithms: each file composes models, rollouts, planners (and later policies, safety)."""
