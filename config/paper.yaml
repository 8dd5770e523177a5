# The paper's experiment (Wu et al., Mathematics 2022, 10, 4342, section 4), exactly.
# One ros__parameters section per node; `heli sim` and the node graph read the same file.
#
# Not given by the paper, and therefore stated here:
#   - the model uncertainty dF = delta_f * F, dG = delta_g * G (we use 10 % on both);
#   - sigma1 (1e-4, docs/design.md section 3);
#   - the LQR weights of the Fig. 2 baseline (Quanser's lab weights).
/**/plant_sim:
  ros__parameters:
    param_set: paper            # Table 2; pitch centripetal term as printed in eq. (1)
    omega: [1.0, 1.0]           # diag(omega): unknown control direction, eq. (4)
    delta_f: [0.1, 0.1]         # dF = delta_f * F (per axis)
    delta_g: 0.1                # dG = delta_g * G
    initial_state: [0.0, 0.0, 0.0, 0.0]   # X1(0) = X2(0) = 0
    integrator: rk4
    physics_rate_hz: 10000.0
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
    lambda: 0.01
    sigma: 1.0e-4
    gamma: 2.0                  # Gamma
    gamma1: [5.0, 5.0]          # Gamma1 = diag(5, 5)
    sigma1: 1.0e-4              # not given in the paper
    printed_signs: false        # true: eqs. (19)-(20) with the printed (+) leakage signs
    rbf_centers: [-1.2, -0.8, -0.4, 0.0, 0.4, 0.8, 1.2]
    rbf_width: 0.5
    rbf_layout: diagonal        # mu_i = c_i * ones(10); phi = [X1, X2, yd, yd', yd'']
    theta_hat0: 0.0
    eta_hat0: [0.0, 0.0]
    kappa0: 0.0

/**/lqr_controller:
  ros__parameters:
    param_set: paper            # the nominal model the design linearises: the plant's set
    variant: paper              # paper (Fig. 2) | ff_lqr_i (Quanser FF+LQR+I)
    q: [200.0, 200.0, 100.0, 100.0]       # Q of the paper LQR (not given by the paper)
    qi: [200.0, 150.0, 100.0, 200.0, 50.0, 50.0]   # Qi of Quanser FF+LQR+I
    r: [1.0, 1.0]
    integrator_limit_v: 5.0
