"""Moved to ``pemn_datagen.scenario.sampler``."""

from .scenario.sampler import *  # noqa: F403
