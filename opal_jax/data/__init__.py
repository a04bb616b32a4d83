"""Datasets: the host `Dataset`, windows of length c and their jittable sampler, loaders for the
real on-disk layouts (D4RL HDF5, Minari, OGBench / plain .npz) and a D4RL-layout writer."""

from opal_jax.data.dataset import Dataset
from opal_jax.data.info import summarize
from opal_jax.data.loaders import detect_layout, infer_timeouts, load_dataset
from opal_jax.data.windows import (
    DeviceData,
    WindowBatch,
    all_windows,
    device_data,
    sample_windows,
    successor_observations,
    window_starts,
)
from opal_jax.data.writers import write_d4rl

__all__ = [
    "Dataset",
    "DeviceData",
    "WindowBatch",
    "all_windows",
    "detect_layout",
    "device_data",
    "infer_timeouts",
    "load_dataset",
    "sample_windows",
    "successor_observations",
    "summarize",
    "window_starts",
    "write_d4rl",
]
