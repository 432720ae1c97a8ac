# rtctrl: the control PC's configuration, for deploy/rtctrl.service (installed as /etc/rtctrl/rtctrl.yaml).
#
# Lists only what differs from the defaults (`rtctrl config show default` documents every key).
# Four CiA 402 drives on a SocketCAN adapter, the loop on an isolated CPU under SCHED_FIFO with
# its memory locked, and the command plane on: the daemon holds the trajectory's end and runs
# until a `stop` command or `systemctl stop rtctrl`. The unit adds
#   --set recording.folder=/var/lib/rtctrl/recordings --set design.cache_dir=/var/cache/rtctrl
# Check it before installing: rtctrl config --config rtctrl.yaml list (loads it: exit 2 and one line
# naming the key when it is wrong) or
#   python -c "import rtctrl.config as c; c.load('rtctrl.yaml')"

drives:
  backend: canopen402           # CiA 402 master over python-can
  interface: socketcan          # Linux SocketCAN: ip link set can0 up type can bitrate 1000000
  channel: can0                 # the adapter (see the udev rule in docs/deployment.md for a stable name)
  rated_torque: 0.25            # N m, your drives' rated torque 0x6076 at the arm (checked at start-up)
  counts_per_rev: 1048576       # counts/rev, your drives' position resolution 0x608F at the arm (checked)

loop:
  overrun: skip                 # real drives: keep the deadline phase, skip late cycles (counted)
  realtime:
    sched_fifo: true            # SCHED_FIFO (the unit gives CAP_SYS_NICE and LimitRTPRIO=80)
    priority: 80                # <= LimitRTPRIO of the unit
    mlockall: true              # no page faults in the loop (CAP_IPC_LOCK, LimitMEMLOCK=infinity)
    cpu: 3                      # the isolated CPU (isolcpus=3 nohz_full=3); in the unit's CPUAffinity

telemetry:
  commands: true                # the command plane: run until `stop`, survive disable and fault_reset
  # zenoh_config: zenoh-acl.json5   # user/password + ACL (the file beside this one; change the passwords)
