# rtctrl default configuration.
#
# Every key is listed with its unit and meaning; the values here are the
# built-in defaults (running without --config gives the same result).
# Override any key from the command line: --set section.key=value
# Units: SI throughout (m, s, kg, N m, rad) unless a comment says otherwise.

robot:                          # 4-RRR planar robot (spec robot.md §3.2; all values our own choice)
  a: 0.25                       # m, half side of the base square; drives at (±a, ±a)
  l1: 0.25                      # m, proximal (driven) arm length
  l2: 0.30                      # m, distal (passive) arm length
  m1: 0.40                      # kg, proximal arm mass (uniform bar)
  m2: 0.30                      # kg, distal arm mass (uniform bar)
  m_p: 0.50                     # kg, tool + central joint mass at P
  i1c: null                     # kg m^2, proximal arm inertia about its centre of mass; null = m1*l1^2/12
  i2c: null                     # kg m^2, distal arm inertia about its centre of mass; null = m2*l2^2/12
  j_d: 0.002                    # kg m^2, drive inertia reflected to the arm (rotor x gear^2)
  b: 0.02                       # N m s/rad, viscous friction per drive (model)
  f_c: 0.0                      # N m, Coulomb friction per drive known to the model (tanh-smoothed)
  eps_c: 0.05                   # rad/s, velocity scale of the tanh smoothing of Coulomb friction
  u_max: 1.0                    # N m, torque limit per drive (at the arm)
  elbow: [1.0, 1.0, 1.0, 1.0]   # 1, working mode sigma_i per leg (+1/-1): theta_i = phi_i + sigma_i*alpha_i
  workspace_half: 0.10          # m, workspace is the square |x|, |y| <= workspace_half
  sin_beta_min: 0.001           # 1, smallest |sin(psi_i - theta_i)| before a pose is called singular

plant:                          # simulated robot (sim_hw.plant); defaults = ideal plant equal to the model
  coulomb_friction: 0.0         # N m, extra Coulomb friction per drive unknown to the model (e.g. 0.01-0.02)
  mass_factor: 1.0              # 1, true masses m1, m2, m_p = factor x model
  inertia_factor: 1.0           # 1, true inertias i1c, i2c, j_d = factor x model
  friction_factor: 1.0          # 1, true viscous b and model Coulomb f_c = factor x model
  torque_limit: null            # N m, physical torque saturation per drive; null = robot.u_max
  encoder_counts: 0             # counts/rev, encoder resolution at the arm; 0 = no quantisation
  encoder_noise: 0.0            # rad, std of independent white encoder noise per drive
  substeps: 1                   # RK4 sub-steps per control period (ZOH torque held over the period)
  seed: 2                       # random seed of the independent encoder noise

trajectory:                     # 'S' reference, quintic time law (spec robot.md §3.8)
  kind: sine_s                  # sine_s (C-infinity) or arcs_s (two 270 deg arcs, only C^1)
  t_start: 1.0                  # s, motion start (at rest before)
  duration: 5.0                 # s, motion duration T of the time law
  t_end: 7.0                    # s, end of the simulated run
  amp_x: 0.05                   # m, sine_s lateral amplitude A_x
  amp_y: 0.08                   # m, sine_s half height B_y (from +B_y to -B_y)
  radius: 0.04                  # m, arcs_s arc radius rho
  center: [0.0, 0.0]            # m, offset (x, y) of the S in the workspace

disturbance:                    # w = [w_a (2); w_y (2)], unit stationary variance (spec robot.md §3.9, paper Fig. 7)
  enabled: true                 # apply the disturbance in simulations (false = all samples zero)
  model: ar                     # shaping filter of the stationary part c (all normalised to the white model's power sum(sigma_w^2)):
                                #   ar (AR(1) per channel; all alpha 0 = white), white, statespace (ss_A..ss_D),
                                #   worst_case[:h2|hinf|ha] (worst case at level design.a of that closed loop, default ha)
  alpha: 0.0                    # 1, model ar: AR(1) coefficient in [0, 1) of every channel not set below; 0 = white noise
  alpha_a: [0.9, 0.9]           # 1, model ar: AR(1) coefficients of the two acceleration channels (empty = alpha); 0.9 = a slowly varying force (19 ms)
  alpha_y: []                   # 1, model ar: AR(1) coefficients of the two measurement channels (empty = alpha)
  sigma_w: [1.0, 1.0, 1.0, 1.0] # 1, std of each channel (a_x, a_y, y_x, y_y) of the white model, in units of sigma_a / sigma_y
  ss_A: []                      # 1, model statespace: A (n x n, row-major), stable
  ss_B: []                      # 1, model statespace: B (n x 4, row-major)
  ss_C: []                      # 1, model statespace: C (4 x n, row-major)
  ss_D: []                      # 1, model statespace: D (4 x 4, row-major); empty = zero
  sigma_a: 0.05                 # m/s^2, std of the acceleration (force) noise per axis: f_ext = M(p) sigma_a w_a
  sigma_y: 0.0002               # m, std of the measured-position noise per axis (encoders: G(p) sigma_y w_y)
  window_start: 4.0             # s, start of the amplitude increase
  window_end: 5.0               # s, end (exclusive) of the amplitude increase
  gain: 5.0                     # 1, amplitude factor inside the window
  seed: 1                       # random seed of the disturbance sequence

design:                         # offline H2 / H-inf / H_a designs (rtctrl design; cached, loaded by the daemon)
  operating_point: [0.0, 0.0, 0.0, 0.0]  # m, m, m/s, m/s: state x* = [px, py, vx, vy] the SDC model is frozen at (centre, at rest)
  a: auto                       # nat/step, anisotropy level of the H_a designs (>= 0; H2 is a = 0, H-inf a -> inf); auto = the disturbance's mean anisotropy (1.661 for the default)
  w_e: 1.0                      # 1, weight W_e on the position error in z = [W_e (p - r); W_u u]
  w_u: 0.01                     # m/(N m), weight W_u on the torques in z
  discretisation: zoh           # zoh | euler: discretisation of the frozen SDC model (sample period = loop.period)
  estimated: state              # state = estimator error x - x^ weighted by 1/(Kalman error std), G 4x2; position = p - p^, G 2x2
  solver: CLARABEL              # CLARABEL | SCS: cvxpy SDP solver
  eps: 1.0e-09                  # 1, strictness margin of every LMI (M >= eps I) in scaled coordinates
  scaling: true                 # solve in scaled coordinates (LQR-based for controllers, Kalman-based for filters)
  delta_form: true              # try the delta-form LMIs first (needed at small sample periods)
  hinf_center_slack: 3.0e-05    # 1, H-inf state feedback / filter: slack on gamma^2 of the centring stage (fallback)
  hinf_recondition_slack: 1.0e-04  # 1, H-inf output feedback: slack on gamma^2 of the reconditioning stage (tried first)
  recondition: false            # also recondition the H2 / H_a output-feedback designs (maximise lambda_min(X - Y^-1))
  recondition_slack: 1.0e-03    # 1, slack on gamma^2 of that reconditioning
  rtol: 1.0e-05                 # 1, accept a design only if |achieved / gamma - 1| <= rtol (achieved re-computed)
  require_optimal: true         # accept only solver status 'optimal' (not 'optimal_inaccurate')
  cache: true                   # store designs in / load them from cache_dir
  cache_dir: ~/.cache/rtctrl    # path, folder of design-<hash>.npz/.json (~ expanded; relative = to the working directory)

controller:                     # online law (rtctrl.control); Q_* are square roots of the weights, J = ||Q (.)||^2
  kind: mpc_ha_reference        # mpc_ha_reference (eqs. 31-41, proposed) | mpc_ha_attenuation (eq. 30) | mpc (23-29) | mpc_tuned (Fig. 4) | ha | h2 | hinf (u = K_x x + K_r r) | ha_output_feedback (eq. 8 on y - r + nominal torque) | computed_torque
  horizon: 20                   # samples, MPC prediction horizon N (preview N*Ts = 40 ms at 2 ms)
  q_yr: [1.0, 1.0]              # 1/m, diagonal of Q_yr on the tracking error (y - r) per step (x, y)
  q_u: [0.001, 0.001, 0.001, 0.001]   # 1/(N m), diagonal of Q_u per step (drives 1..4); sets the minimum-norm torque distribution
  q_du: [0.0002, 0.0002, 0.0002, 0.0002]  # 1/(N m), diagonal of Q_dU on (u - u_Ha) per step (mpc_ha_reference); 0 = conventional MPC
  ha_design: ha                 # ha | h2 | hinf: design whose K_x, K_r / output feedback (A_c..D_c) / filter the MPC kinds use
  ha_law: reference             # reference | output_feedback: u_Ha inside mpc_ha_reference = the reference law K_x x + K_r r (eq. 3) or the H_a output-feedback controller (eq. 8) about the reference's nominal trajectory
  reference_feedforward: static # static = K_r r (eq. 3) | preview = our extension, u* + K_x (x - x*) (nominal feed-forward, no lag) in the reference laws
  estimator: auto               # auto = design at a > 0, kalman at a = 0 | kalman = steady-state Kalman (the a = 0 anisotropic estimator; white disturbance) | design = the filter (H, G) synthesised with that design
  estimator_form: absolute      # absolute (A(x_hat), B(x_hat)) | deviation (paper eq. 1/13: x_hat = x* + dx_hat, x* under u_r)
  solver: riccati               # riccati (Riccati recursion, one compiled kernel; fastest) | cholesky (normal equations) | qr (paper eqs. 39-41, Householder QR) | reduced (exact 2-forces-per-step reduction); same optimum
  torque_limit: box             # box = box-constrained first move (exact, active set) falling back to saturate | saturate = uniform scaling (keeps the direction)
  limits: first_move            # moves the box binds: first_move = the applied move | horizon = all N moves (exact box QP by DAQP when the plan leaves the box)
  anytime: true                 # MPC kinds: apply the certified static law u = K_x x + K_r r when the solve would miss the write deadline (solver_status fallback)
  box_max_iter: 8               # iterations, active-set budget of the box-constrained solve per cycle
  tuned:                        # weights of kind mpc_tuned (found by the automatic search of rtctrl compare)
    q_yr: [1.0, 1.0]            # 1/m, diagonal of Q_yr of the tuned MPC (x, y)
    q_u: [0.003162, 0.003162, 0.003162, 0.003162]  # 1/(N m), diagonal of Q_u of the tuned MPC (drives 1..4); from `rtctrl compare --tune` (J = 2.18)

loop:
  period: 0.002                 # s, control period T; deadlines t0 + k*T on CLOCK_MONOTONIC
  spin: 0.0002                  # s, sleep until deadline - spin, then busy-wait to the deadline (< period)
  overrun: skip                 # skip = jump to the next future deadline, count the skipped ones; the reference follows wall time | catch_up = run late cycles back to back (deterministic replays)
  max_command_age: 0.1          # s, safety stop when the drives' newest torque command is older (the loop stalled); shorter stalls are recorded events
  stale_limit: 3                # cycles, feedback older than this on any drive -> safety stop
  divergence_limit: 0.005       # m, |estimated - measured tool position| beyond this ...
  divergence_cycles: 25         # cycles, ... for this many consecutive cycles (a non-finite estimate at once) = estimator diverged
  on_divergence: stop           # stop = safety stop; warn = one event, the diverged cycles counted, continue
  gc: disable                   # daemon runs (offline runs leave it alone): disable = collect, freeze, disable; freeze = collect + freeze; default = untouched
  duration: null                # s, run length; null = until the trajectory ends
  hist_bin: 1.0e-05             # s, lateness histogram bin width
  hist_max: 0.005               # s, lateness histogram upper end (beyond: overflow count)
  gate_seconds: 1.0             # s, start-up gate: feedback-only cycles before enabling; measures the platform (timing certificate); 0 = none
  allow_degraded: false         # enable even when the gate finds that the platform cannot hold the period
  realtime:                     # OS real-time measures, each off by default; refused -> one warning + a recorded fact
    sched_fifo: false           # run the loop under SCHED_FIFO
    priority: 80                # 1..99, SCHED_FIFO priority
    mlockall: false             # lock all pages in RAM (MCL_CURRENT | MCL_FUTURE)
    cpu: null                   # CPU index to pin the loop process to; null = no pinning

drives:                         # drive backend and CAN bus (CiA 402 cyclic synchronous torque, mode 10)
  backend: sim                  # sim = in-process plant stepped in write(); canopen402 = CiA 402 drives over CAN
  interface: virtual            # python-can interface (virtual, socketcan, pcan, kvaser, ...)
  channel: rtctrl0              # python-can channel (virtual: name shared by the bus peers; socketcan: can0)
  bitrate: 1000000              # bit/s, CAN bit rate (<= 1 Mbit/s); the cyclic frames must fit bus_load_max of it
  node_ids: [1, 2, 3, 4]        # CANopen node id of drive 1..4 (robot drive order)
  rated_torque: 0.25            # N m, motor rated torque 0x6076 at the arm; 0x6071/0x6077 are in 1/1000 of it
  counts_per_rev: 1048576       # counts/rev, position actual 0x6064 per arm revolution (0x608F), checked against the drives
  heartbeat_producer: 0.1       # s, heartbeat period written to every drive (0x1017)
  heartbeat_consumer: 0.25      # s, no heartbeat for this long = heartbeat loss (fault); > heartbeat_producer
  sync_cob_id: 128              # COB-ID of the SYNC the master sends each cycle (0x080; 0x1005)
  tpdo_timeout_cycles: 3        # cycles, TPDO missing this many consecutive cycles = fault 'timeout'
  read_timeout: 0.0005          # s, longest wait in read() for this cycle's TPDOs; later ones count as missed
  bus_load_max: 0.6             # 1, largest worst-case bus load (stuffed SYNC + RPDO + TPDO + heartbeat bits / bitrate / period)
  max_velocity: 20.0            # rad/s, an encoder step > max_velocity x period between fresh samples = fault 'encoder jump'
  sdo_timeout: 0.5              # s, SDO response timeout during configuration
  boot_timeout: 2.0             # s, configure() waits this long for every node's boot-up / operational heartbeat
  enable_timeout: 1.0           # s, activate() / fault_reset() wait this long for the CiA 402 state machine
  command_timeout: 0.2          # s, the drives' own timeout: no RPDO/SYNC for this long -> each drive quick-stops itself (EMCY 0x8250); > loop.max_command_age
  liveness_cycles: 3            # SYNCs, this many SYNCs with an unchanged master cycle counter (RPDO1 byte 4, object 0x2000) -> the drive quick-stops itself (EMCY 0xFF01)
  eds: ""                       # EDS / DCF of the drives (object dictionary; 0x1018 vendor id / product code checked per node); "" = the shipped EDS of the emulated drive
  emulate: none                 # none; inline = emulated CiA 402 drives in this process, stepped right after each SYNC; thread = same, own thread

recording:                      # MCAP recording of every cycle, one file per run
  enabled: true                 # record every run (`rtctrl run --record FILE` names the file, else timestamped in folder)
  folder: recordings            # folder of the timestamped recordings: absolute, or relative = inside $STATE_DIRECTORY (systemd), else $XDG_STATE_HOME/rtctrl, else ~/.local/state/rtctrl
  file_pattern: rtctrl-%Y%m%d-%H%M%S.mcap  # strftime pattern of the local start time, ends in .mcap (-1, -2 ... on collision)
  chunk_time: 0.5               # s, close the open chunk once this old (writer wall clock) or spanning this much loop time (<= 1): bounds crash loss
  chunk_size: 1048576           # B, close the open chunk once it holds this many uncompressed bytes (>= 1024)
  compression: zstd             # chunk compression: zstd | none
  rotate_bytes: 1073741824      # B, continue in <stem>_000001.mcap ... once a file holds this much (each file complete); 0 = never, else >= 65536
  rotate_seconds: 3600.0        # s, continue in a new file once a file spans this much loop time; 0 = never, else >= 1
  keep_files: 0                 # retention: at most this many recordings in folder, oldest deleted first (never the one being written); 0 = no limit
  keep_bytes: 10737418240       # B, retention: oldest recordings deleted until the finished ones total at most this; 0 = no limit
  scene_rate: 25.0              # Hz, Foxglove robot scene /rtctrl/scene + tool frame /rtctrl/tf in the recording (0 = none, <= 200)

telemetry:                      # zenoh keys rtctrl/<name>/{telemetry,status,events,alive,stats,config,cmd/<verb>}
  enabled: true                 # run the zenoh publisher in the sidecar (the recorder runs regardless)
  name: pkm                     # robot name = the <name> key chunk: letters, digits, - and _ (1..64)
  mode: peer                    # zenoh session mode of the daemon: peer | client
  listen: [tcp/127.0.0.1:7447]  # endpoints the daemon listens on (loopback only; tcp/0.0.0.0:7447 = other machines)
  connect: []                   # endpoints the daemon connects to (e.g. a zenoh router tcp/10.0.0.2:7447)
  multicast_scouting: false     # zenoh multicast scouting (LAN discovery)
  gossip_scouting: false        # zenoh gossip scouting (peers learn of peers through peers)
  zenoh_config: null            # path of a zenoh JSON5 file used instead of mode/listen/connect/scouting (e.g. zenoh-acl.json5; relative = beside this file)
  decimation: 1                 # cycles, publish every N-th record on .../telemetry (>= 1; the recorder gets every record)
  status_period: 1.0            # s, period of .../status (> 0, <= 60)
  ring_capacity: 8192           # records, shared-memory ring loop -> sidecar; a sidecar this far behind drops (counted) (>= 16)
  sidecar_nice: 10              # nice value of the sidecar process (0..19); it also avoids loop.realtime.cpu when set
  sidecar_restarts: 3           # a dead (or hung) sidecar is restarted this often per run, each time into <stem>-2.mcap, -3 ...; 0 = never
  sidecar_grace: 2.0            # s, command plane on: no live sidecar (no remote stop) for this long -> the loop stops the robot
  commands: false               # serve the command plane .../cmd/<verb> (restrict senders with zenoh ACL: config/zenoh-acl.json5)
  command_verbs: [enable, disable, stop, start_trajectory, fault_reset]  # verbs accepted when commands are on
  command_timeout: 1.0          # s, a command the loop has not taken by then expires: not carried out, error reply (> 0, <= 30)

foxglove:                       # live Foxglove WebSocket server in the sidecar (the Foxglove app: open ws://127.0.0.1:8765)
  enabled: false                # serve the robot scene, cycle records, status and events live (same topics as the MCAP)
  host: 127.0.0.1               # IP address to bind: 127.0.0.1 / ::1 = this machine only; 0.0.0.0 = the network (no authentication)
  port: 8765                    # TCP port (1..65535; Foxglove's default 8765)
  scene_rate: 25.0              # Hz, rate of the live robot scene /rtctrl/scene and tool frame /rtctrl/tf (> 0, <= 200)
  cycle_rate: 50.0              # Hz, rate of the live cycle records /rtctrl/cycle (> 0, <= 1000; the recording keeps every cycle)
