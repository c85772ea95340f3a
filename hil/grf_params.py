"""The GRF controller's constants and options (:class:`GRFParams`) and its
profiles: "paper-sim" (the authors' simulation) and "paper-real" (their
real-robot node), each a set of constants (PROFILE_CONSTANTS)."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .limits import TICK_RATE_HZ

PUSH_RULES = ("occlusion", "towards-goal", "towards-goal-contact")
# |cross product| (m^2) below which a point counts as on a line: collinear
# points must not be classified by rounding noise (a heading-dependent
# rounding flipped the circling direction and made replays diverge).
COLLINEAR_M2 = 1e-12
COLLINEAR_CXX_M2 = 1e-7       # the C++ orientation() tolerance
CIRCLING_TESTS = ("per-sample", "current")
OCCLUSION_TIES = ("cxx", "exact")
INITIAL_VELOCITIES = ("vmax", "zero")

# Controller profiles (issue 16).  "paper-sim": the authors' simulation code
# (src/grf_colletive_transport.cpp, as the spec describes it); "paper-real":
# their real-robot node (src/real.cpp + src/real.h; read at commit 04ee916,
# the only one the code search holds -- the issue cites 7e89a67).  Setting a
# profile (``with_(profile=...)``) sets these constants; explicit keys given
# with it override them.
PROFILES = ("paper-sim", "paper-real")
PROFILE_CONSTANTS = {
    "paper-sim": dict(sensing_radius_m=0.5, horizon_s=0.5, safezone_m=0.15, vmax_mps=0.06, mass=8000.0,
                      n_proposals=60, proposal_std_mps=0.05, keep_from=0.6, rho=0.4, grad_saturation=1.0,
                      lost_energy=1000.0, initial_velocity="vmax", control_rate_hz=10.0),
    # real.cpp, the constructor Controller::Controller (L6-20): sensing 0.30,
    # safezone 0.15, mass 7.0, vmax 0.30, dt 0.01; initial velocity (vmax,
    # vmax) (L49-51); metropolisHastings(): 100 proposals N(v, 0.05) per
    # axis, burn-in int(0.6 * 101) = 60; targetOcclusion(): push when rate >
    # 0.5; fof_Ust(): 10000 when a same-type neighbour is beyond sensing;
    # main(): ros::Rate rate(15).  (Function names are given where the line
    # numbers of the stored copy are only approximate.)
    "paper-real": dict(sensing_radius_m=0.30, horizon_s=0.01, safezone_m=0.15, vmax_mps=0.30, mass=7.0,
                       n_proposals=100, proposal_std_mps=0.05, keep_from=0.6, rho=0.5, grad_saturation=1.0,
                       lost_energy=10000.0, initial_velocity="vmax", control_rate_hz=15.0),
}
# The wheel mapping each profile's node uses (wheel_mapping.MAPPINGS); None:
# the scenario's / lab's.  real.cpp update(): the e-puck mapping.
PROFILE_MAPPING = {"paper-sim": None, "paper-real": "epuck"}


@dataclass(frozen=True)
class GRFParams:
    """Controller constants.  Defaults are the spec's simulation constants."""

    sensing_radius_m: float = 0.5      # lambda
    horizon_s: float = 0.5             # dt of the prediction p' = p + v dt
    safezone_m: float = 0.15
    vmax_mps: float = 0.06
    mass: float = 8000.0               # weights the kinetic terms only
    n_proposals: int = 60
    proposal_std_mps: float = 0.05
    keep_from: float = 0.6             # output = mean of chain[int(0.6 * 61):]
    temperature: float = 1.0
    rho: float = 0.4                   # push/circle occlusion ratio threshold
    grad_saturation: float = 1.0
    lost_energy: float = 1000.0        # energy of a sample that loses a neighbour / the object
    # Options (improvements; defaults reproduce the reference):
    saturation: str = "linf"           # "linf" (reference) or "euclidean"
    # When to push: "occlusion" (reference: the object hides the goal), or
    # also require that the push moves the object's centre c towards the goal
    # g by more than push_goal_margin_m per metre of push, the push taken
    # along robot -> centre ("towards-goal": (g - c) . u > margin, u the unit
    # vector from p' to c) or along robot -> its nearest sensed object point,
    # i.e. the face normal it pushes along ("towards-goal-contact").  Both use
    # the object's centre, which the spec's robot does not know.
    push_rule: str = "occlusion"
    push_goal_margin_m: float = 0.0
    # Faithfulness to the authors' C++ (rezeck/grf_transport,
    # src/grf_colletive_transport.cpp, commit 7e89a67; line numbers of that
    # commit).  Each default is the C++ behaviour; the other value is this
    # project's earlier reading of the spec.
    # * circling_test: the circling-direction test (``goCWise``, about lines
    #   640-680) runs for every sample at the predicted position p' = p + v dt
    #   (``fof_Ut`` moves the robot first, about lines 400-401), counting only
    #   object points closer than lambda to p' ("per-sample"); "current": once
    #   per robot at its current position.
    circling_test: str = "per-sample"
    # * occlusion_tie: the push/circle decision (``targetOcclusion``):
    #   rate = min(cw/(ccw+eps), ccw/(cw+eps)) + eps (eps = DBL_EPSILON) and
    #   push when rate > rho, so an exact rho (counts 2:5, 4:10, 6:15) pushes
    #   ("cxx"); "exact": push when min(cw/ccw, ccw/cw) > rho (ties circle).
    occlusion_tie: str = "cxx"
    # * collinear_tol: ``orientation(p, q, r)`` counts r as on the line p->q
    #   when |(q.y-p.y)(r.x-q.x) - (q.x-p.x)(r.y-q.y)| <= 1e-7 (m^2; the front
    #   segment p->q has length lambda/2).  The earlier value was 1e-12.
    collinear_tol: float = COLLINEAR_CXX_M2
    # * initial_velocity: the robots' velocity before the first tick (the
    #   first chains' start), (vmax, vmax) in the C++ constructor (about lines
    #   74-75), "vmax"; "zero" is the earlier (0, 0).
    initial_velocity: str = "vmax"
    # The controller profile (PROFILES): "paper-real" switches the energies to
    # the real-robot node's rules (see :func:`energies_real`); its constants
    # come from PROFILE_CONSTANTS when it is set with :meth:`with_`.
    profile: str = "paper-sim"
    # Control ticks per second in the fallback (the plant's clock); hardware
    # trials run at the lab's tick_rate_hz.  The real node runs at 15 Hz.
    control_rate_hz: float = TICK_RATE_HZ

    def __post_init__(self):
        if self.saturation not in ("linf", "euclidean"):
            raise ValueError(f"saturation must be 'linf' or 'euclidean', got {self.saturation!r}")
        if self.push_rule not in PUSH_RULES:
            raise ValueError(f"push_rule must be one of {', '.join(PUSH_RULES)}, got {self.push_rule!r}")
        for name in ("sensing_radius_m", "horizon_s", "vmax_mps", "mass", "proposal_std_mps"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name, allowed in (("circling_test", CIRCLING_TESTS), ("occlusion_tie", OCCLUSION_TIES),
                              ("initial_velocity", INITIAL_VELOCITIES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        if not 0 <= self.collinear_tol < 1e-3:
            raise ValueError(f"collinear_tol must be in [0, 1e-3), got {self.collinear_tol}")
        if self.push_goal_margin_m < 0:
            raise ValueError(f"push_goal_margin_m must be >= 0, got {self.push_goal_margin_m}")
        if self.n_proposals < 1:
            raise ValueError("n_proposals must be >= 1")
        if self.profile not in PROFILES:
            raise ValueError(f"profile must be one of {', '.join(PROFILES)}, got {self.profile!r}")
        if not 1.0 <= self.control_rate_hz <= 50.0:
            raise ValueError(f"control_rate_hz must be in [1, 50], got {self.control_rate_hz}")
        if self.profile == "paper-real":
            for name, value in (("push_rule", "occlusion"), ("circling_test", "per-sample")):
                if getattr(self, name) != value:
                    raise ValueError(f"{name} {getattr(self, name)!r} is not available with profile "
                                     f"'paper-real' (its node has {value!r} only)")

    def with_(self, **kw) -> "GRFParams":
        """A copy with ``kw`` replaced.  A new ``profile`` first brings its
        constants (PROFILE_CONSTANTS); the other keys then override them."""
        prof = kw.get("profile", self.profile)
        if prof != self.profile:
            if prof not in PROFILES:
                raise ValueError(f"profile must be one of {', '.join(PROFILES)}, got {prof!r}")
            kw = {**PROFILE_CONSTANTS[prof], **kw}
        return replace(self, **kw)

    @property
    def mapping(self) -> str | None:
        """The wheel mapping the profile's node uses (None: the scenario's)."""
        return PROFILE_MAPPING[self.profile]

    @property
    def keep_index(self) -> int:
        return int(self.keep_from * (self.n_proposals + 1))


def initial_velocities(n_robots: int, params: GRFParams) -> np.ndarray:
    """(N, 2) velocities before the first tick: (vmax, vmax) as in the C++
    constructor (``initial_velocity="vmax"``), or zero."""
    v = params.vmax_mps if params.initial_velocity == "vmax" else 0.0
    return np.full((n_robots, 2), v)
