"""Vectorized roll-out of every trial of a population at once (one numpy lane per trial)."""

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from airhockey import table as T
from airhockey.physics import collide_mallet, collide_rim, damp
from airhockey.policies import Tactic, clamp_to_half, intend, mirror, planner_tactic
from airhockey.sensors import Sensors, measure
from airhockey.users import OpponentParams, UserParams, sample_opponents, sample_users

NOISE_FLOOR_FORCE = 0.05  # N, motor noise SD at zero force
NOISE_CORRELATION = 0.03  # s, motor noise is low-pass (not white) like muscle force noise
HAPTIC_DELAY = 0.06  # s, long-latency reflex: how late the user answers the guidance force


@dataclass(frozen=True)
class Drift:
    """People who change within one sitting: from trial `after` on, each of `users` either tires
    ("fatigue": reflexes slower by `slower`×, compliance to the guidance × `compliance`, a slower
    equilibrium point and a noisier hand) or becomes another person ("switch": the parameters and
    tactic of user (u + 1) mod n). The random draws are those of the population without drift, so
    the same seed gives the same trials up to the change."""

    users: tuple[int, ...]
    after: int
    kind: str = "fatigue"
    slower: float = 1.6
    compliance: float = 0.4

    def __post_init__(self):
        if self.kind not in ("fatigue", "switch"):
            raise ValueError(f"drift kind is fatigue or switch, not {self.kind!r}")


@dataclass(frozen=True)
class Plans:
    """Planned segments: at a time t the robot commits to a reference for the next `horizon` steps
    instead of following its planner step by step, and the person is simulated under it, which
    gives the ground truth of a forecast under that plan. A plan is the planner's (its reference
    at t, held) or, with probability `perturbed`, a perturbed one: the held reference plus an
    offset drawn uniformly in a disc of radius `offset` (handle frame, m), reached by a linear ramp
    over a random number of steps, with stiffness and damping scaled by a factor drawn in `gains`.

    With `pairs`, every trial is one counterfactual pair: two lanes with the same person, the same
    opponent and the same random draws, identical up to a segment at a random time in `pair_start`,
    where one gets the planner's plan and its twin a perturbed one; both end with the segment.
    Draws of the plans come from a generator of their own, so without `pairs` the trials are those
    of the same seed up to each lane's first segment."""

    horizon: int = 50
    gap: tuple[int, int] = (50, 150)  # steps before the first segment and between segments
    perturbed: float = 0.5
    offset: float = 0.012
    gains: tuple[float, float] = (0.5, 1.5)
    pairs: bool = False
    pair_start: tuple[int, int] = (100, 400)

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}


@dataclass
class Population:
    """The data contract's arrays (models/contract.py) plus the truth behind them."""

    state: np.ndarray  # (N, 12) user paddle pos, vel; opponent pos, vel; puck pos, vel (table, m)
    robot: np.ndarray  # (N, 2) guidance force on the handle (N)
    human: np.ndarray  # (N, 2) handle position (m, device frame)
    next_human: np.ndarray  # (N, 2) handle position one step later
    user: np.ndarray  # (N,)
    episode: np.ndarray  # (N,) trial index within the user
    users: UserParams
    seed: int
    noise_floor_mse: np.ndarray  # (N, 2) variance of next_human caused by motor noise alone
    intent_offset: np.ndarray  # (N, 2) equilibrium point minus handle: the hidden part of the push
    reference: np.ndarray  # (N, 2) the guidance reference at each step (handle frame, m)
    guide_gains: np.ndarray  # (N, 3) stiffness (N/m), damping (N s/m) and force limit (N) of the guidance
    plan_step: np.ndarray  # (N,) step k of a planned segment (Plans), -1 outside one
    drift: Drift | None = None
    sensors: Sensors | None = None  # None: exact positions and velocities
    plans: Plans | None = None


def handle_to_table(h: np.ndarray) -> np.ndarray:
    return np.asarray(T.HANDLE_ORIGIN) + T.HANDLE_SCALE * h


def table_to_handle(p: np.ndarray) -> np.ndarray:
    return (p - np.asarray(T.HANDLE_ORIGIN)) / T.HANDLE_SCALE


def clip_norm(v: np.ndarray, limit: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return v * np.minimum(1.0, limit[:, None] / np.maximum(n, 1e-12))


def simulate_population(
    n_users: int = 20,
    seed: int = 0,
    trials: tuple[int, int] = (80, 88),
    steps_mean: float = 905.0,
    steps_sd: float = 40.0,
    progress: Callable | None = None,
    drift: Drift | None = None,
    sensors: Sensors | None = None,
    plans: Plans | None = None,
) -> Population:
    """Simulate n_users, each with a uniform number of trials in `trials` (inclusive).

    `progress`, if given, wraps the time loop (e.g. tqdm). `drift`: people who change (Drift).
    `sensors`: record the handle as a real device's sensors would (airhockey/sensors.py), from
    random draws of their own, so the trials are those of the same seed without sensors.
    `plans`: planned segments or counterfactual pairs (Plans); with pairs, `trials` counts pairs.
    """
    rng = np.random.default_rng(seed)
    users = sample_users(n_users, rng)
    n_trials = rng.integers(trials[0], trials[1] + 1, n_users)
    # Twins (Plans.pairs) are adjacent lanes that share every random draw: each draw is made once
    # per pair and repeated. With one copy the draws are those of a population without plans.
    copies = 2 if plans is not None and plans.pairs else 1
    lane_user = np.repeat(np.arange(n_users), copies * n_trials)
    lane_episode = np.concatenate([np.arange(copies * k) for k in n_trials])
    n = len(lane_user)

    def shared(a):
        return np.repeat(a, copies, axis=0)

    prng = np.random.default_rng([seed, 2])
    if copies == 2:
        start = shared(prng.integers(plans.pair_start[0], plans.pair_start[1] + 1, n // 2))
        length = start + plans.horizon
    else:
        length = np.clip(rng.normal(steps_mean, steps_sd, n).round().astype(int), 100, None)
    t_max = int(length.max())
    schedule = _PlanSchedule(plans, length, t_max, prng, start if copies == 2 else None)

    up = users  # per-lane views of the user's parameters
    changed = np.zeros(len(lane_user), bool) if drift is None else np.isin(lane_user, drift.users)
    changed &= lane_episode >= (drift.after if drift else 0)
    source = np.where(changed, (lane_user + 1) % n_users, lane_user) if drift and drift.kind == "switch" else lane_user
    mass, stiff, damp_u = up.arm_mass[source], up.stiffness[source], up.damping[source]
    vigor, comp, gain = up.vigor_time[source], up.compliance[source], up.noise_gain[source]
    reaction = up.reaction_delay[source]
    if drift is not None and drift.kind == "fatigue":
        reaction = np.where(changed, reaction * drift.slower, reaction)
        vigor = np.where(changed, vigor * drift.slower, vigor)
        gain = np.where(changed, gain * drift.slower, gain)
        comp = np.where(changed, comp * drift.compliance, comp)
    delay = np.round(reaction / T.DT).astype(int)
    haptic_delay = round(HAPTIC_DELAY / T.DT)
    tactic = up.tactic(source)
    opp = _repeat_opponents(sample_opponents(n // copies, rng), copies)
    opp_delay = np.round(opp.reaction_delay / T.DT).astype(int)
    guide = planner_tactic(n)
    puck_damping = shared(rng.uniform(*T.PUCK_DAMPING, n // copies))
    h_lo = table_to_handle(np.array([-T.LENGTH / 2 + T.MALLET_RADIUS, -T.WIDTH / 2 + T.MALLET_RADIUS]))
    h_hi = table_to_handle(np.array([-T.MALLET_RADIUS, T.WIDTH / 2 - T.MALLET_RADIUS]))

    # Initial conditions.
    h = table_to_handle(np.stack([-T.LENGTH / 2 + tactic.home_x, tactic.home_y], 1))
    hv = np.zeros((n, 2))
    eq = h.copy()  # the user's moving equilibrium point (handle frame)
    o_pos = mirror(np.stack([-T.LENGTH / 2 + opp.tactic.home_x, opp.tactic.home_y], 1))
    o_vel = np.zeros((n, 2))
    p_pos, p_vel = _serve(rng, np.zeros(n), copies)
    noise = np.zeros((n, 2))
    slow_time = np.zeros(n)
    a_noise = np.exp(-T.DT / NOISE_CORRELATION)

    rows = np.arange(n)
    puck_hist = np.zeros((t_max, n, 4))
    force_hist = np.zeros((t_max, n, 2))
    out = np.zeros((t_max, n, 26), dtype=np.float32)
    noise_var = np.zeros((t_max, n, 2), dtype=np.float32)

    steps = range(t_max)
    for t in progress(steps) if progress else steps:
        paddle, paddle_v = handle_to_table(h), T.HANDLE_SCALE * hv
        puck_hist[t] = np.concatenate([p_pos, p_vel], 1)

        # Robot guidance: spring-damper toward the planner's reference (or a plan), saturated.
        ref, gains = schedule.reference(t, table_to_handle(intend(p_pos, p_vel, paddle, guide)))
        f_robot = guidance_force(ref, h, hv, gains)
        force_hist[t] = f_robot
        out[t, :, 20:22], out[t, :, 22:25], out[t, :, 25] = ref, gains, schedule.step[t]

        out[t, :, :12] = np.concatenate([paddle, paddle_v, o_pos, o_vel, p_pos, p_vel], 1)
        out[t, :, 12:14] = f_robot
        out[t, :, 14:16] = h

        # The user sees the puck `delay` steps late and answers the guidance after a reflex delay.
        seen = puck_hist[np.maximum(t - delay, 0), rows]
        # People offset their own delay by extrapolating what they saw (a forward model); this
        # fails only when the puck bounced in the meantime.
        guess = seen[:, :2] + seen[:, 2:] * (delay * T.DT)[:, None]
        goal = table_to_handle(intend(guess, seen[:, 2:], paddle, tactic))
        eq += (goal - eq) * (T.DT / vigor)[:, None]
        felt = force_hist[max(t - haptic_delay, 0)]
        out[t, :, 18:20] = eq - h
        f_intent = stiff[:, None] * (eq - h) - damp_u[:, None] * hv - (1 - comp)[:, None] * felt
        sd = gain[:, None] * np.abs(f_intent) + NOISE_FLOOR_FORCE
        noise = a_noise * noise + np.sqrt(1 - a_noise**2) * sd * shared(rng.standard_normal((n // copies, 2)))
        acc = (f_intent + noise + f_robot - T.DEVICE_DAMPING * hv) / mass[:, None]
        # Variance the fresh part of the noise adds to the next position (semi-implicit Euler).
        noise_var[t] = (1 - a_noise**2) * (sd * T.DT**2 / mass[:, None]) ** 2
        hv = hv + acc * T.DT
        h = h + hv * T.DT
        hit_wall = (h < h_lo) | (h > h_hi)
        h = np.clip(h, h_lo, h_hi)
        hv = np.where(hit_wall, 0.0, hv)
        out[t, :, 16:18] = h

        # Opponent: speed- and acceleration-limited approach to its own (mirrored) target.
        o_seen = puck_hist[np.maximum(t - opp_delay, 0), rows]
        o_target = mirror(intend(mirror(o_seen[:, :2]), mirror(o_seen[:, 2:]), mirror(o_pos), opp.tactic))
        v_des = clip_norm(opp.gain[:, None] * (o_target - o_pos), opp.max_speed)
        o_vel = o_vel + clip_norm(v_des - o_vel, opp.max_accel * T.DT)
        o_pos = mirror(clamp_to_half(mirror(o_pos + o_vel * T.DT)))

        # Puck: glide, hit mallets, bounce off rims, score or get stuck.
        p_vel = damp(p_vel, puck_damping, T.DT)
        p_pos = p_pos + p_vel * T.DT
        new_paddle, new_paddle_v = handle_to_table(h), T.HANDLE_SCALE * hv
        p_pos, p_vel, _ = collide_mallet(p_pos, p_vel, new_paddle, new_paddle_v)
        p_pos, p_vel, _ = collide_mallet(p_pos, p_vel, o_pos, o_vel)
        p_pos, p_vel, scored = collide_rim(p_pos, p_vel)
        slow_time = np.where(np.linalg.norm(p_vel, axis=1) < T.STUCK_SPEED, slow_time + T.DT, 0.0)
        reset = (scored != 0) | (slow_time > T.STUCK_TIME)
        if reset.any():
            # After a goal the conceding side gets the puck; a stuck puck is served from the centre.
            side = np.where(scored != 0, scored.astype(float), 0.0)
            new_pos, new_vel = _serve(rng, side, copies)
            p_pos = np.where(reset[:, None], new_pos, p_pos)
            p_vel = np.where(reset[:, None], new_vel, p_vel)
            slow_time[reset] = 0.0

    valid = np.arange(t_max)[None, :] < length[:, None]  # (n, t_max), lanes in (user, episode) order
    flat = out.transpose(1, 0, 2)[valid]
    user, episode = np.repeat(lane_user, length), np.repeat(lane_episode, length)
    noise_floor = noise_var.transpose(1, 0, 2)[valid]
    if sensors is not None:
        rng_s = np.random.default_rng([seed, 1])
        h, nh, hv = measure(flat[:, 14:16], flat[:, 16:18], user, episode, sensors, rng_s)
        flat[:, 0:2], flat[:, 2:4] = handle_to_table(h), T.HANDLE_SCALE * hv
        flat[:, 14:16], flat[:, 16:18] = h, nh
        noise_floor = noise_floor + np.float32(sensors.target_variance())
    return Population(
        state=flat[:, :12],
        robot=flat[:, 12:14],
        human=flat[:, 14:16],
        next_human=flat[:, 16:18],
        user=user,
        episode=episode,
        users=users,
        seed=seed,
        noise_floor_mse=noise_floor,
        intent_offset=flat[:, 18:20],
        reference=flat[:, 20:22],
        guide_gains=flat[:, 22:25],
        plan_step=flat[:, 25].astype(np.int16),
        drift=drift,
        sensors=sensors,
        plans=plans,
    )


def guidance_force(ref: np.ndarray, h: np.ndarray, hv: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """The robot's force on the handle: a spring-damper toward `ref`, saturated at the limit.
    gains (n, 3): stiffness, damping, force limit."""
    return clip_norm(gains[:, :1] * (ref - h) - gains[:, 1:2] * hv, gains[:, 2])


class _PlanSchedule:
    """Which steps of which lane are planned (Plans), and the reference and gains at each step."""

    def __init__(self, plans: Plans | None, length: np.ndarray, t_max: int, rng, pair_start=None):
        n = len(length)
        self.plans = plans
        self.step = np.full((t_max, n), -1, np.int16)
        self.gain = np.ones(n)
        self.offset = np.zeros((n, 2))
        self.ramp = np.ones(n)
        self.held = np.zeros((n, 2))
        self._segments = {}  # (t, lane) of each segment's first step → (perturbed, offset, ramp, gain)
        if plans is None:
            return
        T_ = plans.horizon
        for lane in range(n):
            if pair_start is not None:
                starts = [int(pair_start[lane])]
            else:
                starts, s = [], int(rng.integers(plans.gap[0], plans.gap[1] + 1))
                while s + T_ <= length[lane]:
                    starts.append(s)
                    s += T_ + int(rng.integers(plans.gap[0], plans.gap[1] + 1))
            for s in starts:
                self.step[s : s + T_, lane] = np.arange(T_)
                perturbed = lane % 2 == 1 if pair_start is not None else rng.random() < plans.perturbed
                r, a = plans.offset * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
                self._segments[(s, lane)] = (
                    perturbed,
                    (r * np.cos(a), r * np.sin(a)),
                    int(rng.integers(1, T_ + 1)),
                    rng.uniform(*plans.gains),
                )

    def reference(self, t: int, planner_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The reference (n, 2) and gains (n, 3) at step t, the planner's reference where unplanned."""
        n = len(planner_ref)
        gains = np.tile([T.GUIDE_STIFFNESS, T.GUIDE_DAMPING, T.GUIDE_FORCE_LIMIT], (n, 1))
        if self.plans is None:
            return planner_ref, gains
        k = self.step[t]
        for lane in np.flatnonzero(k == 0):
            perturbed, offset, ramp, gain = self._segments[(t, lane)]
            self.held[lane] = planner_ref[lane]
            self.offset[lane] = offset if perturbed else (0.0, 0.0)
            self.gain[lane] = gain if perturbed else 1.0
            self.ramp[lane] = ramp
        planned = k >= 0
        ramp = np.minimum(1.0, (k + 1) / self.ramp)[:, None]
        ref = np.where(planned[:, None], self.held + ramp * self.offset, planner_ref)
        gains[:, :2] *= np.where(planned, self.gain, 1.0)[:, None]
        return ref, gains


def _repeat_opponents(o: OpponentParams, copies: int) -> OpponentParams:
    rep = lambda a: np.repeat(a, copies, axis=0)  # noqa: E731
    tactic = Tactic(**{k: rep(v) for k, v in o.tactic.__dict__.items()})
    return OpponentParams(rep(o.max_speed), rep(o.max_accel), rep(o.gain), rep(o.reaction_delay), tactic)


def _serve(rng: np.random.Generator, side: np.ndarray, copies: int = 1):
    """Puck positions and velocities for a serve, one draw per `copies` adjacent lanes. side -1/+1:
    placed resting in that player's half (the player who conceded); 0: from the centre toward a
    random side."""
    m = len(side) // copies
    y = np.repeat(rng.uniform(-0.3, 0.3, m), copies)
    pos = np.stack([side * 0.45, y], 1)
    speed = np.repeat(rng.uniform(0.5, 2.0, m), copies)
    angle = np.repeat(rng.uniform(-0.5, 0.5, m) + np.where(rng.random(m) < 0.5, 0.0, np.pi), copies)
    vel = np.where((side == 0)[:, None], speed[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1), 0.0)
    return pos, vel
