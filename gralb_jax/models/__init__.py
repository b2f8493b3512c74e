"""Dynamics models and normalisation."""

from gralb_jax.models.dynamics import MLPDynamics, RecurrentDynamics, count_macs
from gralb_jax.models.normalizer import Normalizer, fit_normalizer

__all__ = ["MLPDynamics", "Normalizer", "RecurrentDynamics", "count_macs", "fit_normalizer"]
