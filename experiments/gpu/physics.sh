# Sourced first by the device-call scripts here, before anything costs device time (it installs
# nothing): the ant integrator a call uses and the files that depend on it.
# INTEGRATOR unset or Euler = ours (unset here, so Euler calls use the default files and need no
# tags); RK4 = D4RL's. Anything else exits 2 at once.
# `data_file ENV` is data/<ENV>.hdf5, or data/<ENV>-RK4.hdf5 under RK4: the same file
# `data generate` writes by default (opal_jax/envs/registry.py, default_dataset_path).
# `runs_dir ENV` is runs/gpu/<ENV>, or runs/gpu/<ENV>-RK4: other physics, other data, own run dirs.
[ "${INTEGRATOR:-}" != Euler ] || unset INTEGRATOR
case ${INTEGRATOR:-} in
  "" | RK4) ;;
  *) echo "${0##*/}: INTEGRATOR=$INTEGRATOR: give Euler (ours, the default) or RK4 (D4RL's)"; exit 2 ;;
esac
data_file() { echo "data/$1${INTEGRATOR:+-$INTEGRATOR}.hdf5"; }
runs_dir() { echo "runs/gpu/$1${INTEGRATOR:+-$INTEGRATOR}"; }
