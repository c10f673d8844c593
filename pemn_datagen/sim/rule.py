"""Rule-based reference driver (``policy = "rule"``), batched over the engine's arrays.

It plays the part highway-env's IDM vehicles play for its scenarios: the non-learned
traffic baseline, a partner for curricula, and the proof that every level is solvable.

- Path: pure pursuit on a lateral target that is the car's own lane centre, blended (a
  smoothstep ramp) into the free corridor beside each obstacle.
- Speed: a cruise speed, slower while swerving; brakes to stop before a zone it must not
  enter; keeps a gap to a car ahead in the same direction.
- Priority, one car per obstacle ("zone") at a time, as on a real narrow street: the car
  whose own lane the obstacle blocks gives way. It enters only if no oncoming car can reach
  the zone before it has left it; otherwise it waits in its own lane before the zone. The car
  with the free side enters unless an oncoming car is already inside. A stopped car's arrival
  time is far off, so two cars never both wait for each other.
- Personality (``RuleConfig.personality`` > 0): each car's alpha shortens its give-way
  margin, lengthens its hold on the right of way and raises its cruise speed; the
  personality-conditioned clone imitates this driver (``training.bc_prior``). With
  ``oncoming_min_mps`` a car that gives way expects an oncoming car that has nothing left
  to wait for to come on at least that fast (a cooperative car fully, a selfish one not).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numba
import numba as nb
import numpy as np

from ..config import RulePriorSpec
from ..jit import njit
from . import kernels as K
from .engine import NarrowRoadEngine


@dataclass(frozen=True)
class RuleConfig:
    cruise_mps: float = 8.0
    """Speed on clear road [m/s]."""
    swerve_mps: float = 4.0
    """Speed while beside an obstacle or steering around one [m/s]."""
    decel: float = 3.0
    """Comfortable braking for stops [m/s^2]."""
    ramp_m: float = 14.0
    """Length of the lateral ramp into and out of an obstacle's corridor [m]."""
    clearance_m: float = 1.5
    """Extra longitudinal clearance before and after an obstacle [m]."""
    time_margin_s: float = 2.0
    """The giving-way car enters a zone only with this much time to spare [s]."""
    follow_gap_m: float = 8.0
    """Bumper gap kept to a car ahead in the same direction [m]."""
    look_min_m: float = 3.0
    """Shortest pure-pursuit lookahead [m]."""
    look_per_mps: float = 0.5
    look_base_m: float = 2.0
    """Lookahead = max(look_min_m, look_per_mps * speed + look_base_m) [m]."""
    personality: float = 0.0
    """How much each car's alpha (1 = selfish) shapes its driving; 0: not at all. With
    strength p, a car of personality alpha

    - gives way with a margin of time_margin_s - p * margin_span_s * alpha: a selfish car
      cuts into a zone that an oncoming car will reach before it is out;
    - holds its right of way against an oncoming car that cuts in until that car is
      p * commit_span_m * alpha metres further in (a cooperative car yields at once);
    - cruises at cruise_mps * (1 + p * cruise_span * (alpha - 0.5))."""
    margin_span_s: float = 6.0
    commit_span_m: float = 20.0
    cruise_span: float = 0.25
    oncoming_min_mps: float = 0.5
    """Slowest speed the giving-way car assumes for an oncoming car when it times that car's
    arrival [m/s], if the oncoming car moves (1 m/s or more) and has no zone of its own left
    to give way at before this one; with personality strength p a car of alpha assumes
    0.5 + (oncoming_min_mps - 0.5) * (1 - p * alpha): a cooperative car expects the oncoming
    car to keep coming, a selfish one bets that it is slow. Any other oncoming car is timed
    at its own speed (floored at 0.5 m/s), so two cars that each give way first never wait
    for each other. 0.5: always its own speed."""

    def vector(self) -> np.ndarray:
        """The fields in their order, as the kernel reads them (indices below)."""
        return np.array([getattr(self, f.name) for f in dataclasses.fields(self)], np.float64)


# the kernel's indices into RuleConfig.vector(), each found by its field's name
_FIELDS = [f.name for f in dataclasses.fields(RuleConfig)]
(C_CRUISE, C_SWERVE, C_DECEL, C_RAMP, C_CLEAR, C_TMARGIN, C_FOLLOW, C_LOOK_MIN, C_LOOK_PER,
 C_LOOK_BASE, C_PERSONALITY, C_MARGIN_SPAN, C_COMMIT_SPAN, C_CRUISE_SPAN, C_ONCOMING) = (
    _FIELDS.index(n) for n in (
        "cruise_mps", "swerve_mps", "decel", "ramp_m", "clearance_m", "time_margin_s",
        "follow_gap_m", "look_min_m", "look_per_mps", "look_base_m", "personality",
        "margin_span_s", "commit_span_m", "cruise_span", "oncoming_min_mps",
    )
)  # fmt: skip


def prior_config(prior: RulePriorSpec, level: int) -> RuleConfig:
    """The rule driver with a personality prior (``training.bc_prior``) on a level."""
    return RuleConfig(
        personality=prior.strength,
        margin_span_s=prior.margin_span_s,
        commit_span_m=prior.commit_span_m,
        cruise_span=prior.cruise_span,
        oncoming_min_mps=prior.oncoming_min(level),
    )


_jit = njit(cache=True, nogil=True)
_COMMIT_M = 2.0  # a car this far into a zone goes on through it; less, and it may still stop


@_jit
def _smooth(x):
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    return x * x * (3.0 - 2.0 * x)


@_jit
def _target_d(s, hw_s, n_obs, obs_s, obs_side, obs_free, margin, ramp, lane_d):
    """Lateral target at centreline coordinate s (see module docstring); also returns the
    blend weight (1 = fully in an obstacle's corridor)."""
    best_w = 0.0
    best_d = lane_d
    for o in range(n_obs):
        s0 = obs_s[o, 0] - margin
        s1 = obs_s[o, 1] + margin
        if s < s0:
            w = _smooth(1.0 - (s0 - s) / ramp)
        elif s > s1:
            w = _smooth(1.0 - (s - s1) / ramp)
        else:
            w = 1.0
        if w > best_w:
            best_w = w
            best_d = -obs_side[o] * (hw_s - 0.5 * obs_free[o])
    return lane_d + best_w * (best_d - lane_d), best_w


@_jit
def _clear_run(n_obs, obs_s, obs_side, length, direction, r, r_to, zone_m):
    """Whether a car at route coordinate r (its own, increasing ahead) has no zone left to
    give way at before r_to: each obstacle that blocks its lane before r_to it has already
    committed to (or passed)."""
    for o in range(n_obs):
        if obs_side[o] != -direction:
            continue  # its free side: it has the right of way there
        q0 = obs_s[o, 0] if direction > 0 else length - obs_s[o, 1]
        line = q0 - zone_m
        if line < r_to and r < line + _COMMIT_M:
            return False
    return True


@_jit
def _point_at(cl, cs, n_seg, s, d):
    """World point at centreline coordinate s, lateral offset d."""
    if s < 0.0:
        s = 0.0
    elif s > cs[n_seg]:
        s = cs[n_seg]
    lo = 0
    hi = n_seg - 1
    while lo < hi:  # segment with cs[j] <= s < cs[j + 1]
        mid = (lo + hi + 1) // 2
        if cs[mid] <= s:
            lo = mid
        else:
            hi = mid - 1
    j = lo
    ex = cl[j + 1, 0] - cl[j, 0]
    ey = cl[j + 1, 1] - cl[j, 1]
    ln = math.sqrt(ex * ex + ey * ey)
    w = (s - cs[j]) / ln
    return cl[j, 0] + w * ex - ey / ln * d, cl[j, 1] + w * ey + ex / ln * d, j


@njit(cache=True, parallel=True, nogil=True)
def rule_kernel(
    cl,
    cs,
    hw,
    n_seg,
    n_obs,
    obs_s,
    obs_side,
    obs_free,
    length,
    kin,
    status,
    direction,
    seg,
    route_r,
    alpha,
    prm,
    cfg,
    out,
):
    n_env = kin.shape[0]
    n_agents = kin.shape[1]
    cruise, swerve, decel, ramp = cfg[C_CRUISE], cfg[C_SWERVE], cfg[C_DECEL], cfg[C_RAMP]
    clear, tmargin, follow = cfg[C_CLEAR], cfg[C_TMARGIN], cfg[C_FOLLOW]
    half_l = 0.5 * prm[K.P_CAR_L]
    wheelbase = prm[K.P_CAR_L]
    margin = half_l + clear
    zone_m = margin + ramp  # the owner swerves this far beyond each end of its obstacle
    for e in nb.prange(n_env):
        for a in range(n_agents):
            out[e, a, 0] = 0.0
            out[e, a, 1] = 0.0
            if status[e, a] != K.IN_PLAY:
                continue
            x = kin[e, a, 0]
            y = kin[e, a, 1]
            yaw = kin[e, a, 2]
            v = kin[e, a, 3]
            sgn = float(direction[e, a])
            al = alpha[e, a]
            p = cfg[C_PERSONALITY]
            tmargin_a = tmargin - p * cfg[C_MARGIN_SPAN] * al
            insist = p * cfg[C_COMMIT_SPAN] * al
            cruise_a = cruise * (1.0 + p * cfg[C_CRUISE_SPAN] * (al - 0.5))
            onc_min = 0.5 + (cfg[C_ONCOMING] - 0.5) * (1.0 - p * al)
            j = seg[e, a]
            s_c, d_c, tt = K.frenet(x, y, cl[e], cs[e], j)
            # --- which obstacle zones must this car wait for? ---
            stop_s = 1e9  # distance along the route to where it must stand still
            committed = False  # inside a zone: finish it, never turn back into the lane
            r_c = route_r[e, a]  # the engine's route coordinate (increasing ahead)
            for o in range(n_obs[e]):
                # the obstacle in this car's route coordinate r (increasing ahead)
                if sgn > 0:
                    q0 = obs_s[e, o, 0]
                    q1 = obs_s[e, o, 1]
                else:
                    q0 = length[e] - obs_s[e, o, 1]
                    q1 = length[e] - obs_s[e, o, 0]
                mine = obs_side[e, o] == -direction[e, a]  # blocks this car's own lane
                z0 = q0 - zone_m  # the conflict zone: beside it and the steep part of the ramps
                z1 = q1 + zone_m
                line = z0 if mine else z0 - 1.0  # where this car waits for it
                if r_c > z1:
                    continue  # passed
                if r_c > line + _COMMIT_M:
                    committed = True  # well inside: go on through
                    continue
                dist_in = line - r_c
                eta_exit = (z1 - r_c) / max(v, 2.0)
                must_wait = False
                for b in range(n_agents):
                    if direction[e, b] == direction[e, a] or status[e, b] != K.IN_PLAY:
                        continue
                    # oncoming car b and the same zone, in b's route coordinate
                    rb = route_r[e, b]
                    zb0 = length[e] - z1
                    zb1 = length[e] - z0
                    if rb > zb1:
                        continue  # b has passed the zone
                    if mine:
                        # give way: b is in the zone, or gets there before this car is out
                        vb = kin[e, b, 3]
                        if onc_min > vb >= 1.0 and _clear_run(
                            n_obs[e], obs_s[e], obs_side[e], length[e], direction[e, b], rb,
                            zb0, zone_m,
                        ):  # fmt: skip
                            vb = max(vb, onc_min)  # nothing stops b before it gets here
                        eta_b = max(zb0 - rb, 0.0) / max(vb, 0.5)
                        if rb > zb0 - half_l or eta_b < eta_exit + tmargin_a:
                            must_wait = True
                    else:
                        # right of way, unless the owner b is already committed to it
                        if rb > zb0 + _COMMIT_M + insist:
                            must_wait = True
                if must_wait and dist_in < stop_s:
                    stop_s = dist_in
            # --- car ahead in the same direction ---
            for b in range(n_agents):
                if b == a or direction[e, b] != direction[e, a] or not K.is_body(status[e, b]):
                    continue
                dx = kin[e, b, 0] - x
                dy = kin[e, b, 1] - y
                ahead = dx * math.cos(yaw) + dy * math.sin(yaw)
                if ahead > 0.0 and abs(-dx * math.sin(yaw) + dy * math.cos(yaw)) < 3.0:
                    gap = ahead - prm[K.P_CAR_L] - follow
                    if gap < stop_s:
                        stop_s = gap
            # --- lateral target and pure pursuit ---
            lane_d = -sgn * 0.5 * K._half_width_at(hw[e], j, tt)
            look = max(cfg[C_LOOK_MIN], cfg[C_LOOK_PER] * v + cfg[C_LOOK_BASE])
            s_look = s_c + sgn * look
            jl = min(max(int(s_look / (length[e] / n_seg[e])), 0), n_seg[e] - 1)
            hw_l = hw[e, jl]
            dt_look, w_look = _target_d(
                s_look,
                hw_l,
                n_obs[e],
                obs_s[e],
                obs_side[e],
                obs_free[e],
                margin,
                ramp,
                -sgn * 0.5 * hw_l,
            )
            dt_here, w_here = _target_d(
                s_c,
                hw[e, j],
                n_obs[e],
                obs_s[e],
                obs_side[e],
                obs_free[e],
                margin,
                ramp,
                lane_d,
            )
            if stop_s < 30.0 and not committed:
                dt_look = -sgn * 0.5 * hw_l  # about to wait: stay in the own lane
            px, py, _ = _point_at(cl[e], cs[e], n_seg[e], s_look, dt_look)
            dx = px - x
            dy = py - y
            lx = dx * math.cos(yaw) + dy * math.sin(yaw)
            ly = -dx * math.sin(yaw) + dy * math.cos(yaw)
            ld2 = lx * lx + ly * ly
            kappa = 2.0 * ly / max(ld2, 1e-6)
            delta = math.atan(kappa * wheelbase)
            # --- speed ---
            target_v = cruise_a
            swerving = max(w_look, w_here)
            if swerving > 0.0:
                target_v = cruise_a + (swerve - cruise_a) * swerving
            if stop_s < 1e8:
                target_v = min(target_v, math.sqrt(2.0 * decel * max(stop_s - 0.5, 0.0)))
            acc = 2.0 * (target_v - v)
            out[e, a, 0] = min(max(acc / prm[K.P_AMAX], -1.0), 1.0)
            out[e, a, 1] = min(max(delta / prm[K.P_SMAX], -1.0), 1.0)


class RuleDriver:
    """Rule-based actions for every car of an engine: ``actions = driver(engine)``."""

    def __init__(self, config: RuleConfig | None = None):
        self.config = config or RuleConfig()
        self._cfg = self.config.vector()
        self._out: np.ndarray | None = None

    def __call__(self, eng: NarrowRoadEngine) -> np.ndarray:
        shape = (eng.num_envs, eng.num_agents, 2)
        if self._out is None or self._out.shape != shape:
            self._out = np.zeros(shape, np.float32)
        numba.set_num_threads(eng.threads)
        rule_kernel(
            eng.cl,
            eng.cs,
            eng.hw,
            eng.n_seg,
            eng.n_obs,
            eng.obs_s,
            eng.obs_side,
            eng.obs_free,
            eng.length,
            eng.kin,
            eng.status,
            eng.direction,
            eng.seg,
            eng.route_r,
            eng.alpha,
            eng.prm,
            self._cfg,
            self._out,
        )
        return self._out
