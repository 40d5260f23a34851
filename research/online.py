"""The replay of people's streams through online adaptation (`fastadapt online`).

Each person of a dataset of the data contract is registered as `/adapt` would from their first
trials (a stretch of `support_rows` // `support_trials` rows of each, in time order), then their next
trials are streamed one row a message in time order through one connection, as the service's
stream answers them: the window reads the connection's rows, each answer is made before the next
row arrives, and that row's hand is the outcome the online state learns from
(models/online.py, the same code the stream runs). The static model (the stored version, what
the stream answered before) and the unadapted one (the population's bias) are scored on the
same rows. Seed s uses the person's trials from s·(support + session + later) on, so seeds are
disjoint draws of the same people and every comparison is paired on the same rows.

A second, later session (`later_trials`) asks what storing would buy: the static model against
the state registration stores, the state the first session ended with (what a stream stores: Θ
and the region), and that state with its gain P too.
"""

from dataclasses import asdict, dataclass, replace

import numpy as np

from models.api import Model
from models.contract import GROUPS, INPUTS
from models.online import Calibration, OnlineHead, OnlineSettings, support_rms
from models.window import join_windows

DT = 0.01  # the simulator's 100 Hz: a row's time in a stream


@dataclass(frozen=True)
class Draw:
    support_trials: int = 5
    support_rows: int = 1000
    session_trials: int = 6
    later_trials: int = 3

    def trials(self, seed: int, available: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        each = self.support_trials + self.session_trials + self.later_trials
        k = available[seed * each : (seed + 1) * each]
        if len(k) < each:
            raise ValueError(f"seed {seed} needs {(seed + 1) * each} trials a person; a person has {len(available)}")
        a, b = self.support_trials, self.support_trials + self.session_trials
        return k[:a], k[a:b], k[b:]


def _rows(data, user, trials) -> np.ndarray:
    return np.flatnonzero((data.user == user) & np.isin(data.episode, trials))


def register(model: Model, data, user, trials, rows: int):
    """The support `/adapt` gets: a stretch of each trial, in time order, the trial as its episode."""
    each, idx = rows // len(trials), []
    for k in trials:
        r = _rows(data, user, [k])
        idx.append(r[:each])
    idx = np.concatenate(idx)
    phi, report = model.adapt(*(getattr(data, g)[idx] for g in GROUPS), episode=data.episode[idx])
    return phi, report.support_mse_after, idx


class Session:
    """One connection's rows: joined inputs, each row's `W_h h` under the person's bias, the static
    and unadapted answers, and which rows have a real outcome (the next row of the same trial)."""

    def __init__(self, model: Model, folded, data, idx: np.ndarray, bias: np.ndarray):
        x = np.concatenate([getattr(data, g)[idx] for g in INPUTS], 1).astype(np.float32)
        joined = join_windows(x, model.dims, model.window)  # the connection's window runs on across trials
        self.static, self.a = folded.predict_keeping(bias, joined)
        self.unadapted = folded.head(self.a, folded.bias_for(model.zero_embedding()), x[:, -model.dims["human"] :])
        self.human = data.human[idx].astype(np.float32)
        self.truth = data.next_human[idx]
        ep = data.episode[idx]
        self.scored = np.append(ep[1:] == ep[:-1], False)  # the last row's outcome never arrives
        self.std = folded.human_std

    def sq(self, answers: np.ndarray) -> np.ndarray:
        """Each row's normalized squared error (the paper's metric before its mean)."""
        return (((answers - self.truth) / self.std) ** 2).mean(1)


def stream(head: OnlineHead, s: Session) -> dict:
    """Every row through the online state; its answers, radii, and whether each region covered."""
    n = len(s.human)
    answers, radius = np.empty((n, s.human.shape[1])), np.empty(n)
    for i in range(n):
        if i:
            head.observe(s.human[i])  # the next message's hand is the outcome of the last answer
        answers[i], radius[i] = head.predict(s.a[i], s.human[i])
    covered = np.linalg.norm(answers - s.truth, axis=1) <= radius
    return {"answers": answers, "radius": radius, "covered": covered}


def _curve(values: np.ndarray, scored: np.ndarray, seconds: float = 1.0) -> list[float]:
    """Mean of `values` over the scored rows of each `seconds` of the stream."""
    per = round(seconds / DT)
    out = []
    for i in range(0, len(values), per):
        m = scored[i : i + per]
        out.append(float(values[i : i + per][m].mean()) if m.any() else float("nan"))
    return out


def _sums(sq: np.ndarray, scored: np.ndarray, since_s: float = 0.0, until_s: float = np.inf) -> list[float]:
    t = np.arange(len(sq)) * DT
    m = scored & (t >= since_s) & (t < until_s)
    return [float(sq[m].sum()), int(m.sum())]


def person(model, folded, calibration, settings, data, user, seed, draw: Draw) -> dict:
    """One person's replay at one seed: sums of squared errors (sum, rows) in the parts of the
    stream that the goals read, curves of MSE and coverage per second, and the later session."""
    support, session, later = draw.trials(seed, np.unique(data.episode[data.user == user]))
    phi, support_mse, support_idx = register(model, data, user, support, draw.support_rows)
    bias = folded.bias_for(phi)
    out = {"user": int(user), "seed": seed, "support_mse": support_mse}
    s = Session(model, folded, data, _rows(data, user, session), bias)
    head = OnlineHead(folded, bias, support_mse, calibration, settings)
    warm = Session(model, folded, data, support_idx, bias)
    head.fit(warm.a, warm.human, warm.truth)  # what registration stores (models/api.py `online_state`)
    registered = head.state()
    online = stream(head, s)
    sq = {"static": s.sq(s.static), "online": s.sq(online["answers"]), "unadapted": s.sq(s.unadapted)}
    for name, v in sq.items():
        out[name] = {
            "first_20s": _sums(v, s.scored, 0, 20),
            "after_20s": _sums(v, s.scored, 20),
            "all": _sums(v, s.scored),
            "curve": _curve(v, s.scored),
        }
    cov = online["covered"].astype(float)
    out["region"] = {
        "covered": _sums(cov, s.scored),
        "covered_after_10s": _sums(cov, s.scored, 10),
        "radius_mean": float(online["radius"][s.scored].mean()),
        "rms_error": float(np.sqrt(np.mean(np.sum((online["answers"] - s.truth)[s.scored] ** 2, 1)))),
        "curve": _curve(cov, s.scored),
    }
    out["online_updates"], out["online_resets"], out["online_skipped"] = head.updates, head.resets, head.skipped
    if len(later):
        s2 = Session(model, folded, data, _rows(data, user, later), bias)
        answers = {"static": s2.static}
        for name, kept in (
            ("registered", registered),
            ("resumed", head.state()),
            ("resumed_with_gain", head.state(True)),
        ):
            answers[name] = stream(OnlineHead(folded, bias, support_mse, calibration, settings, kept), s2)["answers"]
        out["later"] = {
            name: {"first_10s": _sums(s2.sq(a), s2.scored, 0, 10), "all": _sums(s2.sq(a), s2.scored)}
            for name, a in answers.items()
        }
    return out


def replay(checkpoint, data, seeds=(0, 1, 2), users=None, settings: OnlineSettings | None = None,
           draw: Draw = Draw(), calibration: Calibration | None = None) -> dict:  # fmt: skip
    """Every person of `data` at every seed (see the module's note). The calibration is the
    checkpoint's own unless one is given."""
    model = Model(checkpoint)
    calibration = calibration or Calibration.of(model.info)
    if calibration is None:
        raise ValueError(f"{checkpoint} has no calibration: run `fastadapt calibrate --record` on it first")
    settings = settings or OnlineSettings()
    folded = model.folded()
    users = data.users if users is None else users
    people = [person(model, folded, calibration, settings, data, u, s, draw) for s in seeds for u in users]
    return {
        "model_version": model.version,
        "data": describe(data),
        "settings": asdict(settings),
        "draw": asdict(draw),
        "seeds": list(seeds),
        "people": people,
    }


def describe(data) -> dict:
    """What a result file says of its data: the simulator's seed and sensors, or an import's source."""
    keep = ("source", "seed", "sensors", "trials")
    return {k: data.meta[k] for k in keep if k in data.meta} | {"people": len(data.users), "rows": len(data)}


# Calibration -------------------------------------------------------------------------------


def calibrate(checkpoint, data, settings: OnlineSettings | None = None, level: float = 0.9,
              draw: Draw = Draw(later_trials=0)) -> dict:  # fmt: skip
    """A model's region on people it was not trained on (split conformal on a normalized score):
    the `level` quantile of ‖error‖ ÷ the person's support RMS for /predict, and of ‖error‖ ÷ the
    stream's local scale for the stream's starting multiplier; and the RMS of the head's hidden
    units, which scales the online features. Every person at seed 0 of `draw`."""
    model = Model(checkpoint)
    settings = settings or OnlineSettings()
    folded = model.folded()
    sessions = []
    for u in data.users:
        support, session, _ = draw.trials(0, np.unique(data.episode[data.user == u]))
        phi, support_mse, _ = register(model, data, u, support, draw.support_rows)
        bias = folded.bias_for(phi)
        sessions.append((Session(model, folded, data, _rows(data, u, session), bias), bias, support_mse))
    z = np.concatenate([np.maximum(s.a + b, 0.0) for s, b, _ in sessions])
    feature_rms = float(np.sqrt(np.mean(z**2)))
    predict_scores, stream_scores = [], []
    for s, bias, support_mse in sessions:
        err = np.linalg.norm(s.static - s.truth, axis=1)[s.scored]
        predict_scores.append(err / support_rms(support_mse, folded.human_std))
        start = Calibration(level, 1.0, 1.0, feature_rms)
        head = OnlineHead(folded, bias, support_mse, start, replace(settings, region_rate=0.0))
        scales = np.empty(len(s.human))
        answers = np.empty_like(s.truth)
        for i in range(len(s.human)):
            if i:
                head.observe(s.human[i])
            answers[i], scales[i] = head.predict(s.a[i], s.human[i])  # multiplier 1: the radius is the scale
        stream_scores.append((np.linalg.norm(answers - s.truth, axis=1) / scales)[s.scored])
    return {
        "level": level,
        "predict_quantile": float(np.quantile(np.concatenate(predict_scores), level)),
        "stream_quantile": float(np.quantile(np.concatenate(stream_scores), level)),
        "feature_rms": feature_rms,
        "people": len(sessions),
        "data": describe(data),
        "settings": asdict(settings),
    }


# People who change ------------------------------------------------------------------------


def _trailing(sq: np.ndarray, scored: np.ndarray, rows: int) -> np.ndarray:
    """Each row's MSE over the scored rows of the last `rows` rows."""
    v = np.where(scored, sq, 0.0).cumsum()
    n = scored.cumsum()
    lag = lambda a: np.concatenate([np.zeros(rows), a[:-rows]])  # noqa: E731
    return (v - lag(v)) / np.maximum(n - lag(n), 1)


def drift_person(model, folded, calibration, settings, drifting, steady, user, after, trials, rng,
                 trailing_s: float = 2.0) -> dict:  # fmt: skip
    """Registered from the trials before the change, streamed from trial `after` − 2 through
    `after` + 2 in one connection. Against the model re-adapted offline on 1,000 samples after the
    change: the seconds until the online model's MSE over the last `trailing_s` is within 1.1× of
    it on the same rows (and the static model's, for comparison)."""
    from research.drift import _mse, _support

    phi, support_mse, support_idx = register(model, drifting, user, np.arange(after - 2), 1000)
    bias = folded.bias_for(phi)
    head = OnlineHead(folded, bias, support_mse, calibration, settings)
    warm = Session(model, folded, drifting, support_idx, bias)
    head.fit(warm.a, warm.human, warm.truth)
    idx = _rows(drifting, user, np.arange(after - 2, after + 3))
    s = Session(model, folded, drifting, idx, bias)
    online = stream(head, s)
    change = int(np.flatnonzero(drifting.episode[idx] >= after)[0])
    post = _support(drifting, user, range(after, after + 3), 1000, rng)
    offline_phi, _ = model.adapt(*(getattr(drifting, g)[post] for g in GROUPS), episode=drifting.episode[post])
    offline = Session(model, folded, drifting, idx, folded.bias_for(offline_phi)).static
    evaluation = _rows(drifting, user, np.arange(after + 3, trials))
    rows = round(trailing_s / DT)
    ref = _trailing(s.sq(offline), s.scored, rows)
    out = {"user": int(user), "change_s": change * DT}
    for name, answers in (("online", online["answers"]), ("static", s.static)):
        close = _trailing(s.sq(answers), s.scored, rows) <= 1.1 * ref
        back = np.flatnonzero(close[change + rows :])  # once the trailing span lies after the change
        out[f"{name}_back_s"] = float((back[0] + rows) * DT) if len(back) else None
        out[f"{name}_after_change"] = _sums(s.sq(answers), s.scored, change * DT)
    out["offline_after_change"] = _sums(s.sq(offline), s.scored, change * DT)
    cov = online["covered"].astype(float)
    out["covered_after_change"] = _sums(cov, s.scored, change * DT)
    out["covered_before_change"] = _sums(cov, s.scored, 10, change * DT)
    out["stale"] = _mse(model, phi, drifting, evaluation)
    out["before_on_old_trials"] = _mse(model, phi, steady, evaluation)
    return out


def drift(checkpoint, settings: OnlineSettings | None = None, users: int = 20, seed: int = 21,
          trials: int = 12, after: int = 7) -> dict:  # fmt: skip
    """research/drift.py's people (fatigue, and a switch to the next person) through online adaptation."""
    from airhockey import Drift, simulate_population

    model = Model(checkpoint)
    calibration, settings, folded = Calibration.of(model.info), settings or OnlineSettings(), model.folded()
    steady = simulate_population(users, seed, (trials, trials))
    out = {"model_version": model.version, "seed": seed, "settings": asdict(settings), "results": []}
    for kind in ("fatigue", "switch"):
        drifting = simulate_population(users, seed, (trials, trials), drift=Drift(tuple(range(users)), after, kind))
        rng = np.random.default_rng(seed)
        people = [
            drift_person(model, folded, calibration, settings, drifting, steady, u, after, trials, rng)
            for u in range(users)
        ]
        out["results"].append({"kind": kind, "people": people})
    return out


# The choice and the tables ------------------------------------------------------------------

CANDIDATES = tuple({"prior": p, "drift": q} for p in (3.0, 10.0, 30.0) for q in (1e-5, 3e-5, 1e-4))


def choose(checkpoint, data, seeds=(0,), log=print) -> dict:
    """Every candidate setting replayed on (training) people, and the one chosen: the lowest pooled
    MSE ratio to the static model after 20 s among those under which nobody does worse than the
    static model, in the first 20 s or after."""
    rows = []
    for c in CANDIDATES:
        doc = replay(checkpoint, data, seeds, settings=OnlineSettings(**c))
        rows.append({"settings": c, "summary": summary(doc)})
        log(f"{c}: {rows[-1]['summary']['after_20s']['pooled']:.3f}")
    ok = [r for r in rows if r["summary"]["after_20s"]["worst"] <= 1.0 and r["summary"]["first_20s"]["worst"] <= 1.0]
    best = min(ok, key=lambda r: r["summary"]["after_20s"]["pooled"], default=None)
    return {"choice": best and best["settings"], "candidates": rows, "data": describe(data), "seeds": list(seeds)}


def _ratio(people, part, name, ref="static") -> dict:
    pooled = sum(p[name][part][0] for p in people) / sum(p[ref][part][0] for p in people)
    per = [p[name][part][0] / p[ref][part][0] for p in people]
    return {"pooled": pooled, "worst": max(per), "best": min(per), "per_person": per}


def summary(doc: dict) -> dict:
    """The goals' numbers, over every person and seed, and per seed."""
    people = doc["people"]
    out = {part: _ratio(people, part, "online") for part in ("first_20s", "after_20s")}
    out["unadapted_after_20s"] = _ratio(people, "after_20s", "unadapted")["pooled"]
    out["per_seed_after_20s"] = {
        str(s): _ratio([p for p in people if p["seed"] == s], "after_20s", "online")["pooled"] for s in doc["seeds"]
    }
    cov = [p["region"]["covered_after_10s"][0] / p["region"]["covered_after_10s"][1] for p in people]
    out["coverage"] = {
        "pooled": sum(p["region"]["covered"][0] for p in people) / sum(p["region"]["covered"][1] for p in people),
        "per_person_after_10s": [min(cov), max(cov)],
        "radius_mean": float(np.mean([p["region"]["radius_mean"] for p in people])),
        "rms_error": float(np.sqrt(np.mean([p["region"]["rms_error"] ** 2 for p in people]))),
    }
    later = [p["later"] for p in people if "later" in p]
    if later:
        out["later_first_10s"] = {
            k: sum(q[k]["first_10s"][0] for q in later) / sum(q["static"]["first_10s"][0] for q in later)
            for k in later[0]
            if k != "static"
        }
    return out


def markdown(doc: dict) -> str:
    if "candidates" in doc:
        lines = ["| prior | drift | MSE ÷ static after 20 s, pooled | worst person | worst person, first 20 s |"]
        lines.append("|---:|---:|---:|---:|---:|")
        for r in doc["candidates"]:
            c, s = r["settings"], r["summary"]
            mark = " (chosen)" if c == doc["choice"] else ""
            lines.append(
                f"| {c['prior']:g} | {c['drift']:g}{mark} | {s['after_20s']['pooled']:.3f} | "
                f"{s['after_20s']['worst']:.3f} | {s['first_20s']['worst']:.3f} |"
            )
        return "\n".join(lines) + "\n"
    if "results" in doc:
        return _drift_markdown(doc)
    s = summary(doc)
    seeds = ", ".join(f"{v:.3f}" for v in s["per_seed_after_20s"].values())
    lat = s.get("later_first_10s", {})
    c = s["coverage"]
    return (
        "| measure | value |\n|---|---:|\n"
        f"| MSE ÷ static after 20 s, pooled (per seed) | {s['after_20s']['pooled']:.3f} ({seeds}) |\n"
        f"| worst person after 20 s | {s['after_20s']['worst']:.3f} |\n"
        f"| people at or under 0.90 after 20 s | {sum(r <= 0.9 for r in s['after_20s']['per_person'])} "
        f"of {len(s['after_20s']['per_person'])} |\n"
        f"| first 20 s: pooled, worst person | {s['first_20s']['pooled']:.3f}, {s['first_20s']['worst']:.3f} |\n"
        f"| unadapted (the population's bias) ÷ static after 20 s | {s['unadapted_after_20s']:.3f} |\n"
        f"| 90 % region's coverage, pooled | {c['pooled']:.3f} |\n"
        f"| per person after the first 10 s, lowest and highest | {c['per_person_after_10s'][0]:.3f}, "
        f"{c['per_person_after_10s'][1]:.3f} |\n"
        f"| mean radius; RMS error (mm) | {1e3 * c['radius_mean']:.3f}; {1e3 * c['rms_error']:.3f} |\n"
        + "".join(f"| a later session, first 10 s, ÷ static: {k} | {v:.3f} |\n" for k, v in lat.items())
    )


def _drift_markdown(doc: dict) -> str:
    lines = [
        "| change | people | error rose ≥ 50 % | of those, online back within 1.1× of offline re-adapted in 10 s "
        "| static model the same | online ÷ offline re-adapted after the change, pooled | coverage after the change |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    every = []
    for r in doc["results"]:
        ppl = r["people"]
        rose = [p for p in ppl if p["stale"] >= 1.5 * p["before_on_old_trials"]]
        every += rose

        def within(key, group):
            return sum(p[key] is not None and p[key] <= 10 for p in group)

        ratio = sum(p["online_after_change"][0] for p in ppl) / sum(p["offline_after_change"][0] for p in ppl)
        cov = sum(p["covered_after_change"][0] for p in ppl) / sum(p["covered_after_change"][1] for p in ppl)
        lines.append(
            f"| {r['kind']} | {len(ppl)} | {len(rose)} | {within('online_back_s', rose)} of {len(rose)} | "
            f"{within('static_back_s', rose)} of {len(rose)} | {ratio:.3f} | {cov:.3f} |"
        )
    hit = sum(p["online_back_s"] is not None and p["online_back_s"] <= 10 for p in every)
    lines.append(f"\nAll whose error rose ≥ 50 %: {hit} of {len(every)} back within 10 s.")
    return "\n".join(lines) + "\n"
