"""Parameters of the follower multicopter model (:mod:`services.sim.vehicle`): PX4's
velocity-loop parameters with the simulated airframe, and the wind."""

from __future__ import annotations

from dataclasses import dataclass

G_MPS2 = 9.80665  # PX4 CONSTANTS_ONE_G
SUBSTEP_S = 0.0025  # fixed integration step: results do not depend on the caller's dt


@dataclass(frozen=True)
class Px4MulticopterParams:
    """PX4 parameters (PX4 names, PX4 v1.15 defaults) plus the simulated airframe."""

    MPC_XY_VEL_P_ACC: float = 1.8
    MPC_XY_VEL_I_ACC: float = 0.4
    MPC_XY_VEL_D_ACC: float = 0.2
    MPC_Z_VEL_P_ACC: float = 4.0
    MPC_Z_VEL_I_ACC: float = 2.0
    MPC_Z_VEL_D_ACC: float = 0.0
    MPC_XY_VEL_MAX: float = 12.0  # m/s
    MPC_Z_VEL_MAX_UP: float = 3.0  # m/s
    MPC_Z_VEL_MAX_DN: float = 1.5  # m/s
    MPC_TILTMAX_AIR: float = 45.0  # deg
    MPC_THR_HOVER: float = 0.5  # normalised; the model's true hover thrust
    MPC_THR_MIN: float = 0.12
    MPC_THR_MAX: float = 1.0
    MPC_THR_XY_MARG: float = 0.3
    MPC_VELD_LP: float = 5.0  # Hz, low-pass on the velocity derivative for the D term
    MC_YAW_P: float = 2.8  # 1/s
    MC_YAWRATE_MAX: float = 200.0  # deg/s
    MC_PITCHRATE_MAX: float = 220.0  # deg/s, used as the tilt-rate limit (roll is the same)
    SIH_T_TAU: float = 0.05  # s, motor (collective thrust) time constant
    mass_kg: float = 1.0  # SIH_MASS
    drag_per_s: float = 1.0  # SIH_KDV / SIH_MASS: linear drag against airspeed
    # Calibrated (see module docstring): attitude loop lag and the two loop latencies.
    attitude_time_constant_s: float = 0.05  # thrust-direction lag (attitude + rate loops)
    control_delay_s: float = 0.085  # setpoint -> thrust/attitude command latency
    estimator_delay_s: float = 0.10  # age of the velocity the controller acts on
    # What LOCAL_POSITION_NED reports: velocity with a slowly varying bias in this range.
    ekf_velocity_bias_min_mps: float = 0.3
    ekf_velocity_bias_max_mps: float = 0.6

    def __post_init__(self) -> None:
        if not 0.0 < self.MPC_THR_HOVER < self.MPC_THR_MAX <= 1.0:
            raise ValueError("need 0 < MPC_THR_HOVER < MPC_THR_MAX <= 1")
        if not 0.0 < self.MPC_TILTMAX_AIR < 90.0:
            raise ValueError("MPC_TILTMAX_AIR must be in (0, 90) deg")
        if self.attitude_time_constant_s <= 0.0 or self.SIH_T_TAU <= 0.0:
            raise ValueError("time constants must be positive")
        if self.control_delay_s < 0.0 or self.drag_per_s < 0.0:
            raise ValueError("control_delay_s and drag_per_s must be >= 0")
        if not 0.0 <= self.ekf_velocity_bias_min_mps <= self.ekf_velocity_bias_max_mps:
            raise ValueError("need 0 <= ekf_velocity_bias_min_mps <= ekf_velocity_bias_max_mps")


@dataclass(frozen=True)
class WindModel:
    """Wind in NED: a constant plus first-order Gauss-Markov gusts per axis (zero by default)."""

    mean_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_mps: float = 0.0  # stationary standard deviation of each gust component
    gust_time_constant_s: float = 2.0

    def __post_init__(self) -> None:
        if self.gust_std_mps < 0.0 or self.gust_time_constant_s <= 0.0:
            raise ValueError("gust_std_mps must be >= 0 and gust_time_constant_s > 0")

