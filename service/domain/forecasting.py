"""The forecast over a horizon (models/horizon.py), one use case: the runtime chooses the model and
the person's bias, and the rollout runs behind its own seam (service/domain/offload.py): in
FASTADAPT_FORECAST_PROCESSES processes of their own, or with 0 in threads of this one. In a
thread, K plans of T steps are thousands of small numpy calls that share this interpreter's lock
with the event loop, and a robot's /predict waits between them; a process has a lock of its own
(docs/BENCHMARKS.md, "Does a forecast make a robot wait?").

The rollout's processes get the folded predictors and the kinematics as the server has them
(numpy arrays, pickled once at their start), so they load no checkpoint and no torch."""

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import orjson
from threadpoolctl import threadpool_limits

from models.folded import FoldedPredictor
from models.horizon import Kinematics, forecast, window_of
from models.planned import PlanForecaster
from service.domain.offload import Offload, die_with
from service.errors import BadInput

if TYPE_CHECKING:  # the rollout's processes import what they run, not the runtime and its store
    from service.domain.runtime import CachedUser, Runtime


@dataclass(frozen=True)
class Forecaster:
    """What a forecast needs: the plan forecaster, every other model's folded predictor by version
    (rolled out for the people the plan forecaster does not read), how the state follows the hand,
    and the bound of the hand's values that a forecast must keep (the server's own input bound)."""

    planned: PlanForecaster | None
    folded: dict[str, FoldedPredictor]
    kinematics: Kinematics
    matrices: tuple
    hand_bound: float

    @classmethod
    def of(cls, runtime: "Runtime", hand_bound: float) -> "Forecaster | None":
        if runtime.kinematics is None or runtime.kinematics_matrices is None:
            return None
        models = [(runtime.model, runtime.folded), (runtime.window, runtime.window_folded)]
        folded = {m.version: f for m, f in models if m is not None and f is not None}
        return cls(runtime.horizon, folded, runtime.kinematics, runtime.kinematics_matrices, hand_bound)

    def roll(self, version: str, vector, scale: float, x, recent, reference, gains, single: bool) -> "Rolled":
        region = None
        if self.planned is not None and version == self.planned.version:
            f = self.planned
            before = window_of(None if recent is None else recent[None], x[None], f.config.window)[0]
            window = np.concatenate([before, x[None]])
            pos, vel = f.forecast(window, reference, gains, vector)
            region = f.region(reference.shape[1], scale)
        else:
            folded = self.folded[version]
            pos, vel = forecast(folded, vector, self.kinematics, self.matrices, x, reference, gains, recent)
        if not (np.isfinite(pos).all() and np.isfinite(vel).all() and (np.abs(pos) <= self.hand_bound).all()):
            why = f"the forecast leaves the hand's range (±{self.hand_bound:.6g}): the plan is far outside the data"
            raise BadInput("plan", why)
        shown = {"positions": pos[0], "velocities": vel[0]} if single else {"positions": pos, "velocities": vel}
        return Rolled(pos, vel, region, orjson.dumps(shown, option=orjson.OPT_SERIALIZE_NUMPY)[1:-1])


@dataclass(frozen=True)
class Rolled:
    """A forecast: positions and velocities (K, T, dh), the region of each step (or None), and
    the two as JSON members (`"positions": …,"velocities": …`, one plan's rows where one was
    sent), written where the forecast ran: K × T rows of JSON take a millisecond, which on the
    serving interpreter a robot would wait out."""

    positions: np.ndarray
    velocities: np.ndarray
    region: dict | None
    json_members: bytes


def in_process(forecaster: Forecaster, parent: int, nice: int, blas_threads: int) -> Forecaster:
    """A forecast process's context: the server's forecaster, pickled once as the process starts."""
    die_with(parent)
    os.nice(nice)  # beside a control loop's predictions, the scheduler should favour the serving process
    # A spawned process starts with a BLAS thread a core, which spin between a forecast's products
    # on the cores the serving process needs; the serving process's own count, as it runs them.
    threadpool_limits(blas_threads, user_api="blas")
    return forecaster


async def forecast_for(
    runtime: "Runtime",
    rollouts: Offload[Forecaster | None],
    cached: "CachedUser",
    fed: bool,
    x,
    recent,
    reference,
    gains,
    single=False,
) -> tuple[Rolled, "CachedUser", str]:
    """A person's hand under K plans (Rolled), the embedding that answered and the version of the
    model that forecast (Runtime.forecaster says which)."""
    version, reads, scale, user = runtime.forecaster(cached, fed)
    return (
        await rollouts.run(Forecaster.roll, version, reads, scale, x, recent, reference, gains, single),
        user,
        version,
    )
