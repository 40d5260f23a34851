"""What live quality sees of people who change while the robot runs (`fastadapt drift`).

Simulated people (airhockey `Drift`) are registered from trials before the change, then their
trials are streamed at the simulator's 100 Hz, one connection per trial, through the scoring code
the service runs (models/quality.py), on the model streams are answered by (by default the window
model: each row's prediction reads the rows of its trial before it, as a stream's do). Every
batch's sums are kept, so each drift test, and each of its settings, reads the same scores:
the service's two change tests (`helps`, re-adapting would help: the CUSUM of the log ratio to
φ = 0; `rose`, the error rose: the CUSUM of the log MSE) and the rule they replaced (`old`: the
median of a 10 s span's one-second slices above 1.5× the support MSE for 3 s). Per person: when
each test flagged after the change, how often each signalled on the same person streamed without
the change, the MSE with the stale embedding and with one adapted offline on 1,000 post-change
samples, and the MSE after re-adapting from the live rows at the flag (as `readapt` with source
live takes them). Supports are rows in time order with their trial as the episode.
"""

import numpy as np

from airhockey import Drift, simulate_population
from models.api import Model
from models.contract import INPUTS
from models.quality import QualitySettings, RowBuffer, Scoring, Span, UserQuality
from models.window import join_windows

DT = 0.01  # the simulator's step: rows arrive at 100 Hz
WATCH_S = 0.1  # the stream's watcher scores what is held this often
GROUPS = ("state", "robot", "human", "next_human")


def _rows(pop, user: int, trials) -> np.ndarray:
    return np.flatnonzero((pop.user == user) & np.isin(pop.episode, list(trials)))


def _support(pop, user: int, trials, n: int, rng) -> np.ndarray:
    """About `n` rows in time order: a random stretch of equal length from each trial."""
    each, out = n // len(trials), []
    for k in trials:
        idx = _rows(pop, user, [k])
        start = rng.integers(0, max(1, len(idx) - each))
        out.append(idx[start : start + each])
    return np.concatenate(out)


def _adapt(model: Model, pop, idx):
    return model.adapt(*(getattr(pop, g)[idx] for g in GROUPS), episode=pop.episode[idx])


def _mse(model: Model, phi, pop, idx) -> float:
    """The paper's metric over rows `idx`, each trial predicted as the one episode it is."""
    sq, n = 0.0, 0
    for k in np.unique(pop.episode[idx]):
        rows = idx[pop.episode[idx] == k]
        pred = model.predict(phi, pop.state[rows], pop.robot[rows], pop.human[rows])
        sq += float((((pred - pop.next_human[rows]) / model.norm.std["human"]) ** 2).sum())
        n += rows.size * pred.shape[1]
    return sq / n


class Stream:
    """One person's live scoring, fed trial after trial as the service's streams feed it: every
    batch's (time, adapted squared error, population squared error, rows) is kept."""

    def __init__(self, model: Model, phi, settings: QualitySettings):
        self.model, self.s = model, settings
        self.folded = model.folded()
        self.bias = self.folded.bias_for(phi)
        self.scoring = Scoring.of(model, self.folded)
        self.buffer = RowBuffer(100_000)  # every row: the tests decide afterwards which were live
        self.t, self.episodes, self.batches = 0.0, 0, []

    def trial(self, pop, idx) -> None:
        x = np.concatenate([pop.state[idx], pop.robot[idx], pop.human[idx]], 1).astype(np.float32)
        answers, a = self.folded.predict_keeping(self.bias, join_windows(x, self.model.dims, self.model.window))
        scorer, self.episodes = self.scoring.scorer(self.s.batch_rows), self.episodes + 1
        every = round(WATCH_S / DT)
        for i in range(len(x)):
            self.t += DT
            if scorer.add(x[i], a[i], answers[i]) or (i + 1) % every == 0 or i == len(x) - 1:
                scored = self.scoring.score(scorer)
                if scored is not None:
                    raw, following, adapted, population = scored
                    self.buffer.extend(self.t, raw, following, self.episodes)
                    sums = (round(self.t, 2), float(f"{adapted.sum():.4g}"), float(f"{population.sum():.4g}"))
                    self.batches.append((*sums, len(adapted)))

    def support(self, since: float, until: float) -> dict:
        """The last `buffer_rows` rows scored in [since, until], as `readapt` from live rows takes them."""
        x, following, episode = self.buffer.arrays(since)
        keep = np.flatnonzero(self.buffer.times(since) <= until)[-self.s.buffer_rows :]
        d = self.model.dims
        state, robot, human = np.split(x[keep], np.cumsum([d[g] for g in INPUTS])[:-1], axis=1)
        return {"state": state, "robot": robot, "human": human, "next_human": following[keep], "episode": episode[keep]}


class OldRule:
    """The drift test the service had: the median of a 10 s span's one-second slices' MSE above
    `factor` × the support MSE for `hold_s` (and out of drift after as long below)."""

    def __init__(self, support_mse: float, factor: float = 1.5, hold_s: float = 3.0, min_rows: int = 200):
        self.support_mse, self.factor, self.hold_s, self.min_rows = support_mse, factor, hold_s, min_rows
        self.span, self.alarm, self._crossed = Span(10.0), False, None
        self.left_zero = None

    def add(self, now, adapted, population, rows) -> str | None:
        self.span.add(now, adapted, population, rows)
        if self.span.totals(now)[2] < self.min_rows:
            return None
        above = self.span.median(now) > self.factor * self.support_mse
        if above == self.alarm:
            self._crossed = None
            return None
        self._crossed = now if self._crossed is None else self._crossed
        if now - self._crossed < self.hold_s:
            return None
        self.alarm, self.left_zero, self._crossed = above, self._crossed, None
        return "entered" if above else "left"


def _tests(settings: QualitySettings, support_mse: float) -> dict:
    p = UserQuality(1, support_mse, settings, 0.0)
    return {"helps": p.helps, "rose": p.rose, "old": OldRule(support_mse)}


def replay(batches, settings: QualitySettings, support_mse: float) -> dict:
    """Each test over a stream's batches: [(time entered, estimated onset)]."""
    tests, out = _tests(settings, support_mse), {}
    for name, test in tests.items():
        out[name] = []
        for b in batches:
            if test.add(*b) == "entered":
                out[name].append((b[0], test.left_zero))
    return out


def one_person(model, drifting, steady, user: int, after: int, trials: int, settings, rng) -> dict:
    support = _support(drifting, user, range(after - 2), 1000, rng)
    phi, report = _adapt(model, drifting, support)
    evaluation = _rows(drifting, user, range(after + 3, trials))
    out = {"user": user, "support_mse": report.support_mse_after}
    calm = Stream(model, phi, settings)  # the same person without the change: false alarms
    for k in range(after - 2, trials):
        calm.trial(steady, _rows(steady, user, [k]))
    out["steady_s"], out["steady_batches"] = calm.t, calm.batches
    live = Stream(model, phi, settings)  # with it: two trials before the change, three after
    for k in range(after - 2, after + 3):
        live.trial(drifting, _rows(drifting, user, [k]))
        if k == after - 1:
            out["change_s"] = live.t
    out["batches"] = live.batches
    out["stale"] = _mse(model, phi, drifting, evaluation)
    out["before_on_old_trials"] = _mse(model, phi, steady, evaluation)
    offline, _ = _adapt(model, drifting, _support(drifting, user, range(after, after + 3), 1000, rng))
    out["offline"] = _mse(model, offline, drifting, evaluation)
    flags = replay(live.batches, settings, report.support_mse_after)["helps"]
    flag = next(((t, onset) for t, onset in flags if t > out["change_s"]), None)
    spans = {"at_flag": (flag[1], flag[0]), "after_3_trials": (flag[1], live.t)} if flag else {}
    for name, (since, until) in spans.items():
        s = live.support(since, until)
        if len(s["state"]) >= 10:
            live_phi, _ = model.adapt(*(s[g] for g in GROUPS), episode=s["episode"])
            out[f"live_{name}"], out[f"live_{name}_rows"] = _mse(model, live_phi, drifting, evaluation), len(s["state"])
    return out


def experiment(checkpoint, kind: str, users: int = 20, seed: int = 21, trials: int = 12, after: int = 7) -> dict:
    """Every person of a population drifts (`kind`) from trial `after`; see the module's note."""
    model, settings = Model(checkpoint), QualitySettings()
    drifting = simulate_population(users, seed, (trials, trials), drift=Drift(tuple(range(users)), after, kind))
    steady = simulate_population(users, seed, (trials, trials))
    rng = np.random.default_rng(seed)
    people = [one_person(model, drifting, steady, u, after, trials, settings, rng) for u in range(users)]
    doc = {"kind": kind, "seed": seed, "users": users, "trials": trials, "after": after}
    return doc | {"settings": vars(settings), "model_version": model.version, "people": people}


KINDS = ("fatigue", "switch")
GRID = ((0.25, 10.0), (0.5, 6.0), (0.5, 10.0), (0.5, 15.0), (1.0, 6.0), (1.0, 10.0))  # (k, h) the sweep reads


def run(checkpoint, users: int = 20, seed: int = 21) -> dict:
    doc = {"results": [experiment(checkpoint, k, users, seed) for k in KINDS]}
    return summarized(doc)


def summarized(doc: dict) -> dict:
    """The doc with each test's outcomes under the defaults and the CUSUM grid, replayed once from
    its batches (what `markdown` prints; replaying takes seconds, printing should not)."""
    grid = {f"{k:g},{h:g}": outcomes(doc, QualitySettings(cusum_k=k, cusum_h=h))["helps"] for k, h in GRID}
    return {**doc, "summary": {"default": outcomes(doc, QualitySettings()), "grid": grid}}


def fixable(q: dict) -> bool:
    """Re-adapting would fix the person's error by half or more (the stale MSE ≥ 2× the offline one)."""
    return q["stale"] >= 2 * q["offline"]


def outcomes(doc: dict, settings: QualitySettings) -> dict:
    """Per test: detection delays of the fixable people, of the people whose MSE rose ≥ 50 % and of
    every drifting person (None: not within the three trials), and the false alarms and minutes of
    the steady streams. Each experiment streams the same people steady, so a steady person counts
    once: the alarms are distinct events."""
    names = ("helps", "rose", "old")
    out = {n: {"delays": [], "alarms": 0, "minutes": 0.0, "rose_delays": [], "all_delays": []} for n in names}
    steady_seen = set()
    for r in doc["results"]:
        for q in r["people"]:
            live = replay(q["batches"], settings, q["support_mse"])
            calm = replay(q["steady_batches"], settings, q["support_mse"]) if q["user"] not in steady_seen else None
            steady_seen.add(q["user"])
            for name in out:
                after = [t - q["change_s"] for t, _ in live[name] if t > q["change_s"]]
                first = after[0] if after else None
                if fixable(q):
                    out[name]["delays"].append(first)
                if q["stale"] >= 1.5 * q["before_on_old_trials"]:
                    out[name]["rose_delays"].append(first)
                out[name]["all_delays"].append(first)
                if calm is not None:
                    out[name]["alarms"] += len(calm[name])
                    out[name]["minutes"] += q["steady_s"] / 60
    return out


def _rate(delays, within: float) -> str:
    hit = sum(d is not None and d <= within for d in delays)
    return f"{hit} of {len(delays)} ({100 * hit / max(1, len(delays)):.0f} %)"


def _poisson_interval(count: int, level: float = 0.95) -> tuple[float, float]:
    """The exact (Garwood) interval of a Poisson mean from one count."""
    from scipy.stats import chi2

    a = (1 - level) / 2
    return (0.0 if count == 0 else chi2.ppf(a, 2 * count) / 2), chi2.ppf(1 - a, 2 * count + 2) / 2


def _quantiles(delays) -> str:
    d = [x for x in delays if x is not None]
    return " / ".join(f"{np.percentile(d, p):.1f}" for p in (25, 50, 90)) if d else "–"


NAMES = {
    "helps": "re-adapting would help: CUSUM of log(MSE ÷ φ = 0 MSE) (the drift state)",
    "rose": "the error rose: CUSUM of log MSE",
    "old": "the old rule: 10 s median > 1.5 × support MSE for 3 s",
}


def markdown(doc: dict) -> str:
    s = QualitySettings()
    base = doc["summary"]["default"]
    fix = sum(fixable(q) for r in doc["results"] for q in r["people"])
    total = sum(len(r["people"]) for r in doc["results"])
    lines = [
        f"{fix} of {total} people are fixable (re-adapting offline halves their stale MSE or more). "
        f"Defaults: slices of {s.slice_s:g} s, the in-control level learned over the first {s.learn_s:g} s, "
        f"k = {s.cusum_k:g}, h = {s.cusum_h:g}.",
        "",
        "| test | drifting people flagged within 10 s | fixable people: within 10 s "
        "| detection delay s, 25 / 50 / 90 % "
        "| people whose MSE rose ≥ 50 %: within 10 s | false alarms (distinct steady people) "
        "| per 10 min of steady streaming (95 % interval) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, o in base.items():
        lo, hi = _poisson_interval(o["alarms"])
        per10 = 10 / o["minutes"]
        lines.append(
            f"| {NAMES[name]} | {_rate(o['all_delays'], 10)} | {_rate(o['delays'], 10)} | {_quantiles(o['delays'])} | "
            f"{_rate(o['rose_delays'], 10)} | {o['alarms']} in {o['minutes']:.0f} min | "
            f"{per10 * o['alarms']:.2f} ({per10 * lo:.2f}–{per10 * hi:.2f}) |"
        )
    lines += ["", "The CUSUM's settings (both kinds of change; the drift state's test):", ""]
    lines += ["| k | h | fixable flagged within 10 s | false alarms per 10 min |", "|---:|---:|---:|---:|"]
    for k, h in GRID:
        o = doc["summary"]["grid"][f"{k:g},{h:g}"]
        lines.append(f"| {k:g} | {h:g} | {_rate(o['delays'], 10)} | {10 * o['alarms'] / o['minutes']:.2f} |")
    detail = ["", "Re-adapting from the live rows (median over the people flagged; MSE on the trials after):", ""]
    detail += [
        "| change | stale embedding | at the flag (rows) | 3 trials after the change (rows) "
        "| offline, 1,000 post-change |",
        "|---|---:|---:|---:|---:|",
    ]
    for r in doc["results"]:
        got = [q for q in r["people"] if "live_at_flag" in q]

        def med(key, got=got):
            v = [q[key] for q in got if key in q]
            return f"{np.median(v):.3g}" if v else "–"

        def rows(key, got=got):
            v = [q[key] for q in got if key in q]
            return f" ({int(np.median(v))})" if v else ""

        detail.append(
            f"| {r['kind']} | {med('stale')} | {med('live_at_flag')}{rows('live_at_flag_rows')} | "
            f"{med('live_after_3_trials')}{rows('live_after_3_trials_rows')} | {med('offline')} |"
        )
    return "\n".join(lines + detail) + "\n"
