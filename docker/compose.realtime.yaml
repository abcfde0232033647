# Real-time scheduling for the motion's path in containers (drivers/realtime.py), added to
# docker/compose.yaml:  docker-compose -f docker/compose.yaml -f docker/compose.realtime.yaml up -d
# Under cgroup v1 a container may run SCHED_FIFO threads only within a real-time budget of
# its own (µs of each 1 s period, per CPU), carved out of the Docker daemon's, which is 0
# unless the host gives it one: docker/realtime-budget.sh (or dockerd --cpu-rt-runtime).
# Without a budget these containers fall back to nice values and say so in their `priority`
# log line; a container's nice value counts only among its own processes, so a busy host can
# then starve the whole deployment (all containers share one CPU weight).
# The motor service's budget covers its move compiler (the lowest real-time priority): a move
# compiled at real-time priority draws on it, and a cgroup over its budget stalls every
# real-time thread in it until the next period.
# Each share is well above what the service uses (`docker stats` beside `qspm bench soak
# --containers`; the CHANGELOG has the figures): a share the service outgrows stalls all its
# real-time threads until the next period, and with them the feed.
services:
  sim:
    cpu_rt_runtime: 250000
  router:
    cpu_rt_runtime: 250000
  encoder:
    cpu_rt_runtime: 150000
  motor:
    cpu_rt_runtime: 300000
