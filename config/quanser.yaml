# The rig as it is: the Quanser 2 DOF Helicopter's parameters, its amplifiers (+-24 V pitch,
# +-15 V yaw), encoders (4096 / 8192 counts/rev) with rates estimated from the angles, the
# mechanical pitch stops (the rig rests nose down on the lower one), steps as references and
# faults the saturated actuators can still compensate.  The loop runs at realtime.yaml's
# 1 kHz.  The controller is the bounded-input design of docs/sampled_data.md ("The rig").
/**/plant_sim:
  ros__parameters:
    param_set: quanser          # Quanser's specification; centripetal term M L^2
    omega: [1.0, 1.0]           # diag(omega): unknown control direction, eq. (4)
    delta_f: [0.1, 0.1]         # dF = delta_f * F (per axis)
    delta_g: 0.1                # dG = delta_g * G
    initial_state: [-0.6981317007977318, 0.0, 0.0, 0.0]   # at rest on the lower stop, -40 deg
    integrator: rk4
    physics_rate_hz: 1000.0     # RK4, one step per 1 kHz control period
    control_rate_hz: 1000.0
    duration_s: 30.0
    saturation: true            # the amplifiers
    voltage_limit_v: [24.0, 15.0]
    quantization: true          # the encoders
    encoder_counts: [4096.0, 8192.0]
    rate_estimation: second_order   # rates from the encoder angles: s wc^2 / (s + wc)^2
    rate_cutoff_rad_s: 200.0
    stops: true                 # inelastic pitch stops; the lower one is the rest position
    pitch_stops_deg: [-40.0, 40.0]
    noise_std: [0.0, 0.0, 0.0, 0.0]
    seed: 0
    position_limit_deg: [90.0, 360.0]     # state bounds: the run stops cleanly outside them
    velocity_limit_deg_s: [2000.0, 2000.0]
    continuous_method: RK45
    rtol: 1.0e-8
    atol: 1.0e-10
    cpu_dma_latency_us: 0       # node graph only: idle CPUs poll while the loop runs (docs/nodes.md)

/**/reference:
  ros__parameters:
    type: square                # smoothed square wave: +-10 deg pitch, +-30 deg yaw
    amplitude_deg: [10.0, 30.0]
    offset_deg: [0.0, 0.0]
    period_s: 10.0
    rise_time_s: 1.0

/**/fault_injector:
  ros__parameters:
    faults:
      rig_bias:                 # a bias step the saturated actuators can still compensate
        type: bias_step
        actuators: [pitch, yaw]
        start_s: 12.0
        bias_v: [2.0, -2.0]

/**/adaptive_controller:
  ros__parameters:
    param_set: quanser          # the nominal model the controller knows: the plant's set
    k1: [5.0, 5.0]              # realtime.yaml 25: errors the amplifiers can remove
    k2: [30.0, 30.0]            # realtime.yaml 45: a loop that stays stable with estimated rates
    lambda: 0.1
    sigma: 0.1                  # realtime.yaml 1e-4: the leakage that keeps theta_hat from drifting on the rate noise
    gamma: 2.0
    gamma1: [100.0, 100.0]      # the fault estimate (integral action); 500 winds up on the search
    sigma1: 1.0e-4
    printed_signs: false
    rbf_centers: [-1.2, -0.8, -0.4, 0.0, 0.4, 0.8, 1.2]
    rbf_width: 0.5
    rbf_layout: diagonal
    theta_hat0: 0.0
    eta_hat0: [0.0, 0.0]
    kappa0: 0.9                 # on the first sign region's plateau (N ~ +1.5), not on N's zero
    # Sampled-data design options (docs/sampled_data.md):
    nussbaum_per_axis: true
    nussbaum_scale: 10.0        # sharp sign changes: little time at |N| ~ 0
    nussbaum_limit: 1.5         # |N| <= 1.5: N multiplies the gravity compensation in Xi, too
    kappa_rate_max: 20.0        # a slower search: a saturated recovery must not cross a region
    kappa_deadzone: 0.2         # above the rate estimate's noise and the residual error
    eta_hat_limit: 0.0
    # Bounded-input options (docs/sampled_data.md, "The rig"):
    command_limit_v: [24.0, 15.0]   # the amplifiers: every command inside their range
    anti_windup: false          # freezing kappa would stop the search while it saturates
    anti_windup_aux: true       # auxiliary system: the laws see Z2 - zeta; eta_hat, theta_hat frozen when clipped
    governor_bandwidth: 8.0     # reference governor from the measured state ...
    governor_rate_max: [60.0, 120.0]    # ... with rate [deg/s]: the yaw's, the rig's steady yaw rate at 13 V against the pitch motor's torque ...
    governor_accel_max: [600.0, 300.0]  # ... and acceleration [deg/s^2] limits the motors can follow
    kappa_max: 12.566370614359172   # 4 pi: a bounded search (never reached on the campaigns, measured)
    kappa_monotone: true        # the search only moves on: no sliding across a zero of N
    # The fault-tolerance supervisor (docs/fault_tolerance.md), on; its view of the rig's sensors:
    supervisor: true
    supervisor_encoder_counts: [4096.0, 8192.0]   # the encoders: the residual's noise
    supervisor_rate_order: 2                      # the rates: plant_sim.rate_estimation ...
    supervisor_rate_cutoff_rad_s: 200.0           # ... and its cutoff
    supervisor_filter_rad_s: 30.0                 # below the loop's noise-driven commands
    supervisor_persist_s: 0.0                     # the k-sigma tests carry the noise; a persistence only delays
    supervisor_pitch_stops_deg: [-40.0, 40.0]     # the pitch stops
    supervisor_on_lost: descend                   # a lost yaw rotor: the pitch rotor lands the rig

/**/lqr_controller:
  ros__parameters:
    param_set: quanser
    variant: ff_lqr_i           # Quanser FF+LQR+I
    q: [200.0, 200.0, 100.0, 100.0]
    qi: [200.0, 150.0, 100.0, 200.0, 50.0, 50.0]
    r: [1.0, 1.0]
    integrator_limit_v: 5.0
