"""Policies: maps from observations (or state distributions) to actions, with parameters.

Today PILCO's RBF and linear controllers with sine-squashed actions (``controllers``); the
actors and critics of model-based policy learning (SAC, MBPO, Dreamer) go here next. A policy
acts in an episode through :class:`mbrax.acting.Actor`.
"""
