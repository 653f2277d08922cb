"""Physical parameters of the simulated vehicle (a Synergy N9-class aerobatic RC helicopter).

One frozen :class:`VehicleParams` is passed to every physics function (never a
module global), so ``params.replace(...)`` and ``vmap`` over parameters work.

Sources, cited per value in the comments:
  [P]  Punjani & Abbeel 2015, Sec. V-A: Synergy N9, 4.85 kg, 720 mm blades, two-stroke.
  [S]  Stanford data-set README (see shared/stanford-dataset-facts.md): OS .91 two-stroke,
       Futaba GY611 gyro, GV1 governor, nominal rotor speed 1800 rpm.
  [G]  Gavrilets, Mettler & Feron, "Nonlinear model for a small-size acrobatic helicopter",
       AIAA GNC 2001 (X-Cell 60, 8.2 kg): model structure and magnitudes. Where [G] is
       scaled to the N9 the comment says how.
  [J]  Johnson, "Helicopter Theory" / Padfield, "Helicopter Flight Dynamics": blade-element
       momentum theory, Pitt–Peters dynamic inflow, profile-power factor.
  [M]  Manufacturer catalogue class values (servo speed, engine power, gyro rate limit).
  [A]  Assumed, physically motivated; the comment says why. No value was tuned to make
       any model look better or worse.
"""

from __future__ import annotations

from flax import struct


@struct.dataclass
class VehicleParams:
    """Vehicle constants, SI units (rad, s, m, kg, N, W) unless the name says otherwise."""

    # --- rigid body ---
    mass: float = 4.85  # kg [P]
    ixx: float = 0.106  # kg m², roll: [G] 0.18 scaled by mass 4.85/8.2
    iyy: float = 0.201  # kg m², pitch: [G] 0.34 scaled by mass
    izz: float = 0.166  # kg m², yaw: [G] 0.28 scaled by mass
    rho: float = 1.20  # kg/m³, air density near sea level (Stanford, CA) [A]

    # --- main rotor ---
    radius: float = 0.80  # m, 720 mm blades + hub [P]
    chord: float = 0.060  # m, typical 720 mm 3D blade chord [M]
    num_blades: float = 2.0  # [P] (N9 two-bladed head)
    lift_slope: float = 5.5  # 1/rad, blade section lift-curve slope [G]
    cd0: float = 0.024  # blade profile drag coefficient [G]
    profile_mu_factor: float = 4.65  # profile power growth with advance ratio, (1 + K μ²) [J]
    ct_sigma_max: float = 0.15  # blade loading C_T/σ at stall (soft limit) [J]
    omega_nom: float = 188.5  # rad/s = 1800 rpm, governor set-point [S]
    collective_max: float = 0.21  # rad (±12°): full-stick collective of a 3D set-up [M]
    cyclic_max: float = 0.17  # rad (±10°): full-stick cyclic of a 3D set-up [M]
    hub_stiffness: float = 42.0  # N m/rad, K_β: [G] has 54 (X-Cell); mass-scaled 32; 42 taken between [G/A]
    hub_height: float = 0.22  # m, rotor hub above CG: [G] 0.235
    flybar_lock: float = 0.8  # γ_fb, stabiliser-bar Lock number; τ_flap = 16/(γ_fb Ω) [G]
    cyclic_gain_lat: float = 4.2  # B_δlat, rad flap per rad cyclic (flybar mixing) [G]
    cyclic_gain_lon: float = 4.2  # A_δlon [G]
    blowback_k: float = 0.2  # K_μ, flapping-from-advance-ratio scale [G]
    inflow_floor: float = 0.01  # keeps momentum theory finite in the vortex-ring state [A]

    # --- powertrain (engine + GV1-class governor) ---
    rotor_inertia: float = 0.095  # kg m², two 165 g blades + flybar + reflected engine [A/M]
    engine_power_max: float = 2300.0  # W, OS .91 class two-stroke (~3.1 PS) [M]
    engine_tau: float = 0.15  # s, throttle-to-power lag of a nitro two-stroke [A]
    governor_kp: float = 4.0  # throttle per relative rpm error [A], GV1-class PI
    governor_ki: float = 4.0  # throttle per (relative rpm error · s) [A]

    # --- tail rotor, servo and gyro (GY611 class, heading hold) ---
    tail_radius: float = 0.135  # m, 105 mm tail blades + hub [M]
    tail_chord: float = 0.030  # m [M]
    tail_lift_slope: float = 5.0  # 1/rad [G]
    tail_gear: float = 4.66  # tail/main rotor speed ratio [G]
    tail_arm: float = 0.95  # m, tail rotor hub behind CG: [G] 0.91 scaled to the longer boom
    tail_height: float = 0.08  # m, tail rotor hub above CG [G]
    tail_pitch_max: float = 0.45  # rad (±26°), tail pitch travel [M]
    gyro_rate_max: float = 10.0  # rad/s yaw-rate set-point at full rudder (~570°/s) [M]
    gyro_kp: float = 0.045  # rad tail pitch per rad/s error (proportional path) [A]
    gyro_ki: float = 0.30  # rad tail pitch per rad of heading error (heading hold) [A]

    # --- servos (first-order lag + slew limit, normalised stick units) ---
    servo_tau: float = 0.030  # s, cyclic/collective digital servo (~0.14 s/60°) [M]
    servo_rate: float = 9.5  # 1/s, slew limit: 430°/s servo over ±45° arm throw [M]
    tail_servo_tau: float = 0.020  # s, fast tail servo (GY611 with S9256 class) [M]
    tail_servo_rate: float = 9.0  # rad/s of tail pitch [M]

    # --- fuselage and stabilisers (flat-plate areas, quadratic drag) ---
    fus_area_fwd: float = 0.08  # m², frontal area moving forward (canopy) [G] 0.1 scaled
    fus_area_back: float = 0.12  # m², moving backward (blunt fin/boom end, larger) [A]
    fus_area_side: float = 0.20  # m² [G] 0.22 scaled
    fus_area_down: float = 0.22  # m², moving down (belly, landing gear) [A]
    fus_area_up: float = 0.14  # m², moving up (top, partly shielded by the head) [A], [G] 0.15
    stab_area: float = 0.010  # m², horizontal stabiliser [G]
    stab_arm: float = 0.71  # m behind CG [G]
    fin_area: float = 0.012  # m², vertical fin [G]
    fin_arm: float = 0.95  # m behind CG (at the tail rotor) [A]
    fin_height: float = 0.05  # m above CG [A]
    plate_lift_slope: float = 3.0  # 1/rad, low-aspect-ratio surface [A]

    # --- disturbances ---
    gust_sigma: float = 0.6  # m/s RMS wind gust per axis, light turbulence (MIL-F-8785C low alt.) [A]
    gust_tau: float = 1.5  # s, gust correlation time ≈ L/V at low speed [A]
    vib_force: float = 0.5  # m/s², 1/rev in-plane specific force (well-balanced head) [A]
    vib_force_2rev: float = 0.3  # m/s², 2/rev vertical specific force (two blades) [A]
    vib_moment: float = 1.5  # rad/s², 1/rev angular acceleration amplitude [A]

    # --- derived quantities ---
    @property
    def solidity(self):
        """Main-rotor solidity σ = N c / (π R)."""
        return self.num_blades * self.chord / (3.141592653589793 * self.radius)

    @property
    def tail_solidity(self):
        """Tail-rotor solidity (two blades)."""
        return 2.0 * self.tail_chord / (3.141592653589793 * self.tail_radius)

    @property
    def disc_area(self):
        """Main-rotor disc area πR² [m²]."""
        return 3.141592653589793 * self.radius**2

    def flap_tau(self, omega):
        """Tip-path-plane time constant τ_f = 16 / (γ_fb Ω) [s] ([G], Eq. for τ_e)."""
        return 16.0 / (self.flybar_lock * omega)
