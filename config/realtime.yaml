# The sampled-data design: the paper's controller structure at a real loop rate (500 Hz to
# 1 kHz), any control direction per axis, under faults.  This is the node graph's default
# config (`heli run`, launch/heli.launch.py).  config/paper.yaml stays the paper's exact
# continuous-time setting.  What differs from the paper, and why: docs/sampled_data.md.
#
#   adaptive_controller: lambda 0.01 -> 0.1, gamma1 5 -> 500, per-axis Nussbaum gains,
#       N = 4 kappa^2 cos(kappa) bounded smoothly at |N| <= 3, kappa' limited to 200 rad/s
#       per sample, a dead zone on kappa';
#   plant_sim: control at 1 kHz, physics RK4 at 1 kHz (one step per period; 2 at 500 Hz).
# Not given by the paper, and therefore stated here: as in paper.yaml.
/**/plant_sim:
  ros__parameters:
    param_set: paper            # Table 2; pitch centripetal term as printed in eq. (1)
    omega: [1.0, 1.0]           # diag(omega): unknown control direction, eq. (4)
    delta_f: [0.1, 0.1]         # dF = delta_f * F (per axis)
    delta_g: 0.1                # dG = delta_g * G
    initial_state: [0.0, 0.0, 0.0, 0.0]   # X1(0) = X2(0) = 0
    integrator: rk4
    physics_rate_hz: 1000.0       # RK4, one step per 1 kHz control period
    control_rate_hz: 1000.0
    duration_s: 20.0            # T = 20 s
    saturation: false           # hardware realism is off in the paper's setting
    quantization: false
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
    type: sine                  # yd = [10 pi/180 sin t, 15 pi/180 sin t]
    amplitude_deg: [10.0, 15.0]
    frequency_rad_s: [1.0, 1.0]
    phase_rad: [0.0, 0.0]
    offset_deg: [0.0, 0.0]

/**/fault_injector:
  ros__parameters:
    faults:
      paper_bias:               # f_u = [5 cos t, -5 cos t] for t >= 5 s, u_f = u + f_u (eq. 9)
        type: sinusoidal_bias
        actuators: [pitch, yaw]
        start_s: 5.0
        amplitude_v: [5.0, -5.0]
        frequency_rad_s: 1.0
        phase_rad: 0.0

/**/adaptive_controller:
  ros__parameters:
    param_set: paper            # the nominal model the controller knows (F, G): the plant's set
    k1: [25.0, 25.0]            # K1 = diag(25, 25)
    k2: [45.0, 45.0]            # K2 = diag(45, 45)
    lambda: 0.1                 # paper 0.01: 1/(2 lambda^2) = 5000 needs h < ~1e-4 s; 50 here
    sigma: 1.0e-4
    gamma: 2.0                  # Gamma
    gamma1: [500.0, 500.0]      # paper 5: the fault estimate is the loop's integral action
    sigma1: 1.0e-4              # not given in the paper
    printed_signs: false        # true: eqs. (19)-(20) with the printed (+) leakage signs
    rbf_centers: [-1.2, -0.8, -0.4, 0.0, 0.4, 0.8, 1.2]
    rbf_width: 0.5
    rbf_layout: diagonal        # mu_i = c_i * ones(10); phi = [X1, X2, yd, yd', yd'']
    theta_hat0: 0.0
    eta_hat0: [0.0, 0.0]
    kappa0: 0.0
    # Sampled-data design options (heli_controller.adaptive.DesignOptions):
    nussbaum_per_axis: true     # kappa_pitch, kappa_yaw: the two unknown signs may differ
    nussbaum_scale: 4.0         # N = 4 kappa^2 cos(kappa): a first sign region strong enough to stop in
    nussbaum_limit: 3.0         # |N| <= 3 (tanh): keeps the sampled loop gain below ~2/h
    kappa_rate_max: 200.0       # |kappa'| <= 200 rad/s per sample: no jump past a sign region
    kappa_deadzone: 0.01        # kappa' = 0 while |Z2_i| < 0.01 rad/s: no slow drift towards N = 0
    eta_hat_limit: 0.0          # off: not needed on the campaign's scenarios (measured)
    command_limit_v: 0.0        # off: the paper's rig needs ~50 V to hold pitch against gravity
    anti_windup: false
    # The fault-tolerance supervisor (docs/fault_tolerance.md): on; it reconfigures for a
    # reversed, stuck or lost actuator only, and leaves the law's commands alone otherwise.
    # Its view of these sensors: exact (true rates, no noise, no quantisation), so nothing for
    # its low-pass to take out and no noisy sample for a persistence to reject; both would only
    # delay the decision, which a reversal pays for in tracking error.
    supervisor: true
    supervisor_filter_rad_s: 10000.0  # above the loop's Nyquist (pi x rate): no low-pass
    supervisor_persist_s: 0.0         # a test holds from its first sample

/**/lqr_controller:
  ros__parameters:
    param_set: paper            # the nominal model the design linearises: the plant's set
    variant: paper              # paper (Fig. 2) | ff_lqr_i (Quanser FF+LQR+I)
    q: [200.0, 200.0, 100.0, 100.0]       # Q of the paper LQR (not given by the paper)
    qi: [200.0, 150.0, 100.0, 200.0, 50.0, 50.0]   # Qi of Quanser FF+LQR+I
    r: [1.0, 1.0]
    integrator_limit_v: 5.0
