# Sourced (`. experiments/gpu_harness/gpu_env.sh || exit 1`) by the GPU-machine scripts, from the repository root:
# installs the carried wheels into /tmp/site once per held machine, sets PYTHONPATH, and, when both SLIM and RUN are
# set (the paper-run scripts set RUN), starts $RUN from an evaluation-only copy.
#   WHEELS=DIR  where the wheels are (default .whl, filled by ../shared/device/fetch_wheels.sh). The sweep does not
#               need pyopengl (3.1 MB; MuJoCo imports OpenGL only for EGL/OSMesa rendering), so a directory of the
#               other wheels frees room in the device's 64-MiB carry, e.g. for an evaluation-only copy
#               (experiments/NOTES.md, "The GPU harness": the one-command evaluation of a copy). Without WHEELS:
#               runs/whl_gpu where it was carried, else .whl (the tree with all of .whl outgrew the 64-MiB carry:
#               make it with `mkdir -p runs/whl_gpu && ln -f $(ls .whl/*.whl | grep -v pyopengl) runs/whl_gpu/`).
#   SLIM=FILE   an evaluation-only copy (experiments/gpu_harness/slim_run.py --tar, .tgz or .txz): unpacked into $RUN
#               when $RUN has no sweep.json yet, so the command evaluates and reports a run that an earlier machine
#               trained.
if [ ! -d /tmp/site/mujoco ]; then
  W=${WHEELS:-$( [ -d runs/whl_gpu ] && echo runs/whl_gpu || echo .whl )}
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site "$W"/*.whl \
    || exit 1
fi
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
if [ -n "${SLIM:-}" ] && [ -n "${RUN:-}" ] && [ ! -f "$RUN/sweep.json" ]; then
  mkdir -p "$RUN" && tar xf "$SLIM" -C "$RUN" && echo "$RUN: unpacked from $SLIM" || exit 1
fi
