"""Datasets: the host `Dataset`, windows of length c and their jittable sampler, loaders for the
real on-disk layouts (D4RL HDF5, Minari, OGBench / plain .npz) and a D4RL-layout writer."""

from opal_jax.data.dataset import Dataset
from opal_jax.data.windows import (
    DeviceData,
    WindowBatch,
    all_windows,
    device_data,
    sample_windows,
    successor_observations,
    window_starts,
)

__all__ = [
    "Dataset",
    "DeviceData",
    "WindowBatch",
    "all_windows",
    "device_data",
    "sample_windows",
    "successor_observations",
    "window_starts",
]
