"""Plots of what OPAL learned (matplotlib, Agg backend; written next to a run)."""

from opal_jax.viz.primitives import pca_2d, plot_decoded_rollouts, plot_latents

__all__ = ["pca_2d", "plot_decoded_rollouts", "plot_latents"]
