# rtctrl: hardware-in-the-loop across two processes, over python-can's udp_multicast interface.
#
# A config file lists only what differs from the defaults (config/default.yaml documents every
# key). Our CiA 402 master (backend canopen402) in the daemon talks to four emulated CiA 402 drives
# that run, with the nonlinear plant and their own clock, in a process of their own:
#
#   rtctrl emulate --config config/hil-udp.yaml        # prints "... ready", runs until SIGINT / SIGTERM
#   rtctrl run --config config/hil-udp.yaml --duration 5
#
# udp_multicast carries each CAN frame as a UDP datagram to the multicast group named by the
# channel (python-can needs the msgpack package for it). rtctrl sends them with time to live 0:
# they are looped back to the processes of this host only and never go out on a network. Run
# both processes in a private network namespace whose loopback is up and has the multicast
# route (as root; tests/test_emulate_process.py does so):
#
#   unshare -n sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && ...'
#
# The drives protect themselves: when the daemon stops sending (a stalled or killed master),
# they quick-stop after drives.command_timeout on their own clock and send EMCY 0x8250.

drives:
  backend: canopen402           # CiA 402 cyclic synchronous torque (mode 10) over python-can
  interface: udp_multicast      # python-can's inter-process bus (CAN frames in UDP multicast datagrams)
  channel: 239.74.163.2         # the multicast group (python-can's default IPv4 group; port 43113)
  emulate: none                 # the drives run in the other process (rtctrl emulate)
  # The emulated drives answer a SYNC in ~1 ms (two UDP hops, msgpack, a plant step in Python), real
  # drives in ~0.1-0.5 ms; on a loaded host a few answers come a cycle late:
  read_timeout: 0.001           # wait up to 1 ms for a SYNC's TPDOs in read() (default 0.5 ms)
  tpdo_timeout_cycles: 10       # a drive silent for 10 cycles (20 ms) is faulted (default 3)

loop:
  stale_limit: 10               # feedback older than 10 cycles stops the loop (default 3): as tpdo_timeout_cycles
  allow_degraded: true          # a development HIL on a shared machine: enable the drives even when the
                                # start-up gate finds the platform cannot hold the period (the timing
                                # certificate still says so); never on a control PC with real drives
