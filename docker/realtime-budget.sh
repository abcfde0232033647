#!/usr/bin/env bash
# Give the Docker daemon's cgroup a real-time budget (cgroup v1), so that the containers of
# docker/compose.realtime.yaml can run SCHED_FIFO: what `dockerd --cpu-rt-runtime=US` does.
#   sudo docker/realtime-budget.sh [US]     (default 950000: the overlay's budgets together)
# The host's own budget (kernel.sched_rt_runtime_us, 950000 by default) bounds it. Under
# cgroup v2 there is no per-cgroup real-time budget: it says so and changes nothing.
set -euo pipefail
want="${1:-950000}"
group=/sys/fs/cgroup/cpu/docker
if [ ! -f "$group/cpu.rt_runtime_us" ]; then
  echo "realtime-budget: no $group/cpu.rt_runtime_us (cgroup v2, or Docker's cgroup elsewhere): nothing to do" >&2
  exit 2
fi
host="$(cat /proc/sys/kernel/sched_rt_runtime_us)"
if [ "$host" != "-1" ] && [ "$want" -gt "$host" ]; then
  echo "realtime-budget: $want µs is more than the host's own budget ($host µs)" >&2
  exit 2
fi
echo "$want" > "$group/cpu.rt_runtime_us"
echo "realtime-budget: Docker's cgroup may use $(cat "$group/cpu.rt_runtime_us") µs of real time per second" >&2
