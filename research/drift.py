"""What live quality sees of people who change while the robot runs (`fastadapt drift`).

Simulated people (airhockey `Drift`) are registered from trials before the change, then their
trials are streamed at the simulator's 100 Hz, one connection per trial, through the scoring code
the service runs (models/quality.py) with the service's default settings. Per person: when drift
is flagged after the change, the live MSE before it, after it with the stale embedding, and after
re-adapting from the live rows (those since the drift began, as `readapt` with source live takes
them), against an embedding adapted offline on 1,000 post-change samples. The same people without
the change measure false alarms, and how far their live MSE moves by itself between windows
(`window_spread`), which bounds what any drift test can see within a given time.
"""

import numpy as np

from airhockey import Drift, simulate_population
from models.api import Model
from models.contract import INPUTS
from models.quality import PersonQuality, QualitySettings, RowBuffer, Scoring

DT = 0.01  # the simulator's step: rows arrive at 100 Hz
WATCH_S = 0.1  # the stream's watcher scores what is held this often


def _rows(pop, user: int, trials) -> np.ndarray:
    return np.flatnonzero((pop.user == user) & np.isin(pop.episode, list(trials)))


def _mse(model: Model, phi, pop, idx) -> float:
    pred = model.predict(phi, pop.state[idx], pop.robot[idx], pop.human[idx])
    return float((((pred - pop.next_human[idx]) / model.norm.std["human"]) ** 2).mean())


class Stream:
    """One person's live scoring, fed trial after trial as the service's streams feed it."""

    def __init__(self, model: Model, phi, support_mse: float, settings: QualitySettings):
        self.model, self.s = model, settings
        self.folded = model.folded()
        self.bias = self.folded.bias_for(phi)
        self.scoring = Scoring.of(model, self.folded)
        self.person = PersonQuality(1, support_mse, settings, 0.0)
        self.buffer = RowBuffer(settings.buffer_rows)
        self.t, self.episodes, self.events = 0.0, 0, []
        self.scores: list[tuple[float, float, int]] = []  # (time, squared errors' sum, rows) a batch

    def trial(self, pop, idx) -> None:
        x = np.concatenate([pop.state[idx], pop.robot[idx], pop.human[idx]], 1).astype(np.float32)
        answers, a = self.folded.predict_keeping(self.bias, x)
        scorer, self.episodes = self.scoring.scorer(self.s.batch_rows), self.episodes + 1
        every = round(WATCH_S / DT)
        for i in range(len(x)):
            self.t += DT
            if scorer.add(x[i], a[i], answers[i]) or (i + 1) % every == 0 or i == len(x) - 1:
                scored = self.scoring.score(scorer)
                if scored is not None:
                    raw, following, adapted, population = scored
                    self.buffer.extend(self.t, raw, following, self.episodes)
                    event = self.person.add(self.t, adapted, population)
                    self.scores.append((self.t, float(adapted.sum()), len(adapted)))
                    if event:
                        self.events.append((self.t, event))

    def live_support(self) -> dict:
        p = self.person
        x, following, episode = self.buffer.arrays(p.onset if p.in_drift and p.onset is not None else -np.inf)
        d = self.model.dims
        state, robot, human = np.split(x, np.cumsum([d[g] for g in INPUTS])[:-1], axis=1)
        return {"state": state, "robot": robot, "human": human, "next_human": following, "episode": episode}


def window_spread(scores, seconds: float) -> float:
    """The SD of log MSE over consecutive whole windows of `seconds` of a stream's scores: how
    much a person's live error moves by itself, window to window, which a drift test must outrun."""
    t, sq, rows = np.asarray(scores, np.float64).T
    k = np.floor((t - 1e-9) / seconds).astype(int)
    sq, rows = np.bincount(k, sq), np.bincount(k, rows)
    whole = rows >= 0.9 * seconds / DT
    return float(np.std(np.log(sq[whole] / rows[whole])))


def live_rise(scores, change: float) -> float:
    """MSE of the streamed rows after the change ÷ before it."""
    t, sq, rows = np.asarray(scores, np.float64).T
    after = t > change
    return float((sq[after].sum() / rows[after].sum()) / (sq[~after].sum() / rows[~after].sum()))


SPREAD_S = (5.0, 10.0)  # the windows whose spread `fastadapt drift` reports


def one_person(model, drifting, steady, user: int, after: int, trials: int, settings, rng) -> dict:
    support = rng.choice(_rows(drifting, user, range(after - 2)), 1000, replace=False)
    phi, report = model.adapt(*(getattr(drifting, k)[support] for k in ("state", "robot", "human", "next_human")))
    evaluation = _rows(drifting, user, range(after + 3, trials))
    out = {"user": user, "support_mse": report.support_mse_after}
    # Without the change: the same person's trials, for false alarms.
    calm = Stream(model, phi, report.support_mse_after, settings)
    for k in range(after - 2, trials):
        calm.trial(steady, _rows(steady, user, [k]))
    out["false_alarm"] = any(e == "entered" for _, e in calm.events)
    out["steady_spread"] = {f"{w:g}": window_spread(calm.scores, w) for w in SPREAD_S}
    # With it: the two trials before the change, then the trials after it.
    live = Stream(model, phi, report.support_mse_after, settings)
    for k in (after - 2, after - 1):
        live.trial(drifting, _rows(drifting, user, [k]))
    change = live.t
    out["live_before"] = live.person.live(change)[0]
    readapted = {}
    for k in range(after, after + 3):
        live.trial(drifting, _rows(drifting, user, [k]))
        entered = [t for t, e in live.events if e == "entered" and t > change]
        if entered and "at_flag" not in readapted:
            readapted["at_flag"] = live.live_support()
    entered = [t for t, e in live.events if e == "entered" and t > change]
    out["live_rise"] = live_rise(live.scores, change)
    out["flagged_after_s"] = entered[0] - change if entered else None
    readapted["after_3_trials"] = live.live_support() if entered else {}
    out["stale"] = _mse(model, phi, drifting, evaluation)
    out["before_on_old_trials"] = _mse(model, phi, steady, evaluation)
    offline_rows = rng.choice(_rows(drifting, user, range(after, after + 3)), 1000, replace=False)
    offline, _ = model.adapt(*(getattr(drifting, k)[offline_rows] for k in ("state", "robot", "human", "next_human")))
    out["offline"] = _mse(model, offline, drifting, evaluation)
    for name, s in readapted.items():
        if len(s.get("state", ())) >= 10:
            live_phi, _ = model.adapt(s["state"], s["robot"], s["human"], s["next_human"], episode=s["episode"])
            out[f"live_{name}"], out[f"live_{name}_rows"] = _mse(model, live_phi, drifting, evaluation), len(s["state"])
    return out


def experiment(
    checkpoint, kind: str, users: int = 20, seed: int = 21, trials: int = 12, after: int = 7, **settings
) -> dict:
    """Every person of a population drifts (`kind`) from trial `after`; see the module's note.
    `settings`: QualitySettings fields other than the service's defaults."""
    model, settings = Model(checkpoint), QualitySettings(**settings)
    drifting = simulate_population(users, seed, (trials, trials), drift=Drift(tuple(range(users)), after, kind))
    steady = simulate_population(users, seed, (trials, trials))
    rng = np.random.default_rng(seed)
    people = [one_person(model, drifting, steady, u, after, trials, settings, rng) for u in range(users)]
    return {
        "kind": kind,
        "seed": seed,
        "users": users,
        "trials": trials,
        "after": after,
        "settings": vars(settings),
        "model_version": model.version,
        "people": people,
    }


SWEEP = ((1.5, 3.0), (1.5, 5.0), (1.75, 3.0), (2.0, 3.0), (3.0, 3.0))  # (drift factor, hold s)


def sweep(checkpoint, users: int = 20, seed: int = 21) -> dict:
    """Both kinds of change under the service's default settings and under each of SWEEP."""
    runs = []
    for factor, hold in SWEEP:
        results = [experiment(checkpoint, k, users, seed, drift_factor=factor, drift_hold_s=hold) for k in KINDS]
        runs.append({"drift_factor": factor, "drift_hold_s": hold, "results": results})
    default = QualitySettings()
    return {"default": [default.drift_factor, default.drift_hold_s], "runs": runs}


KINDS = ("fatigue", "switch")


def _rose(r: dict) -> list[dict]:
    return [q for q in r["people"] if q["stale"] >= 1.5 * q["before_on_old_trials"]]


def _flagged(people: list[dict]) -> list[dict]:
    return [q for q in people if q["flagged_after_s"] is not None]


def markdown(doc: dict) -> str:
    default = next(run for run in doc["runs"] if [run["drift_factor"], run["drift_hold_s"]] == doc["default"])
    lines = [
        "| change | people | MSE rose ≥ 50 % | of them flagged | within 10 s | flagged after, median s "
        "| false alarms without the change |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    detail = [
        "| change | MSE before (live) | after, stale embedding | re-adapted from live rows at the flag (rows) "
        "| 3 trials after the change (rows) | adapted offline, 1,000 post-change samples |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in default["results"]:
        rose, p = _rose(r), r["people"]
        flagged = _flagged(rose)
        fast = [q for q in flagged if q["flagged_after_s"] <= 10]
        when = np.median([q["flagged_after_s"] for q in flagged]) if flagged else float("nan")
        alarms = sum(q["false_alarm"] for q in p)
        counts = f"{len(p)} | {len(rose)} | {len(flagged)} | {len(fast)}"
        lines.append(f"| {r['kind']} | {counts} | {when:.1f} | {alarms} of {len(p)} |")

        def col(key, flagged=flagged):
            v = [q[key] for q in flagged if key in q]
            return f"{np.median(v):.3g}" if v else "–"

        def rows(key, flagged=flagged):
            v = [q[key] for q in flagged if key in q]
            return f" ({int(np.median(v))})" if v else ""

        detail.append(
            f"| {r['kind']} | {col('live_before')} | {col('stale')} | {col('live_at_flag')}{rows('live_at_flag_rows')} "
            f"| {col('live_after_3_trials')}{rows('live_after_3_trials_rows')} | {col('offline')} |"
        )
    ratios = {
        key: [q[key] / q["offline"] for r in default["results"] for q in _flagged(r["people"]) if key in q]
        for key in ("live_at_flag", "live_after_3_trials")
    }
    tail = "\n".join(
        f"- {label} ÷ adapted offline, per flagged person: median {np.median(v):.2f} ({min(v):.2f}–{max(v):.2f})"
        for label, v in (
            ("re-adapted at the flag", ratios["live_at_flag"]),
            ("re-adapted 3 trials after the change", ratios["live_after_3_trials"]),
        )
        if v
    )
    grid = ["| drift factor | hold s | MSE rose ≥ 50 %: flagged within 10 s | false alarms |", "|---:|---:|---:|---:|"]
    for run in doc["runs"]:
        rose = [q for r in run["results"] for q in _rose(r)]
        fast = [q for q in _flagged(rose) if q["flagged_after_s"] <= 10]
        alarms = sum(q["false_alarm"] for r in run["results"] for q in r["people"])
        people = sum(len(r["people"]) for r in run["results"])
        grid.append(
            f"| {run['drift_factor']} | {run['drift_hold_s']} | {len(fast)} of {len(rose)} | {alarms} of {people} |"
        )
    spread = [
        "| change | steady stream, SD of log MSE between 5 s windows | between 10 s windows "
        "| MSE rose ≥ 50 %: streamed MSE after the change ÷ before, median (min) | of them ≥ 1.5× |",
        "|---|---:|---:|---:|---:|",
    ]
    for r in default["results"]:
        sd = {w: [q["steady_spread"][f"{w:g}"] for q in r["people"]] for w in SPREAD_S}
        rise = [q["live_rise"] for q in _rose(r)]
        cells = [f"{np.median(v):.2f} ({min(v):.2f}–{max(v):.2f})" for v in sd.values()]
        high = f"{sum(x >= 1.5 for x in rise)} of {len(rise)}"
        spread.append(f"| {r['kind']} | {' | '.join(cells)} | {np.median(rise):.2f} ({min(rise):.2f}) | {high} |")
    return (
        "\n".join(lines)
        + "\n\nMedians over the people flagged (normalized MSE on the trials after those three):\n\n"
        + "\n".join(detail)
        + "\n\n"
        + tail
        + "\n\nThe factor and hold against detection and false alarms (both kinds of change together):\n\n"
        + "\n".join(grid)
        + "\n\nWhat any drift test has to work with: how far a steady person's live MSE moves by itself "
        + f"(a rise by half is {np.log(1.5):.2f} in log), and how much it rose on the rows streamed:\n\n"
        + "\n".join(spread)
        + "\n"
    )
