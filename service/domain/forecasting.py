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

from models.folded import FoldedPredictor
from models.horizon import Kinematics, forecast
from service.domain.offload import Offload, die_with
from service.errors import BadInput

if TYPE_CHECKING:  # the rollout's processes import what they run, not the runtime and its store
    from service.domain.runtime import CachedUser, Runtime


@dataclass(frozen=True)
class Forecaster:
    """What a rollout needs: every forecasting model's folded predictor, by version, and how the
    state follows the hand."""

    folded: dict[str, FoldedPredictor]
    kinematics: Kinematics
    matrices: tuple

    @classmethod
    def of(cls, runtime: "Runtime") -> "Forecaster | None":
        if runtime.kinematics is None:
            return None
        models = [(runtime.model, runtime.folded), (runtime.window, runtime.window_folded)]
        models.append((runtime.horizon, runtime.horizon_folded))
        folded = {m.version: f for m, f in models if m is not None}
        return cls(folded, runtime.kinematics, runtime.kinematics_matrices)

    def roll(self, version: str, bias, x, recent, reference, gains, single: bool) -> "Rolled":
        pos, vel = forecast(self.folded[version], bias, self.kinematics, self.matrices, x, reference, gains, recent)
        if not (np.isfinite(pos).all() and np.isfinite(vel).all()):  # a plan far outside anything trained on
            raise BadInput("plan", "the forecast left the range of float32: the plan is far outside the model's data")
        shown = {"positions": pos[0], "velocities": vel[0]} if single else {"positions": pos, "velocities": vel}
        return Rolled(pos, vel, orjson.dumps(shown, option=orjson.OPT_SERIALIZE_NUMPY)[1:-1])


@dataclass(frozen=True)
class Rolled:
    """A rollout: positions and velocities (K, T, dh), and the two as JSON members (`"positions":
    …,"velocities": …`, one plan's rows where one was sent), written where the rollout ran: K × T
    rows of JSON take a millisecond, which on the serving interpreter a robot would wait out."""

    positions: np.ndarray
    velocities: np.ndarray
    json_members: bytes


_forecaster: Forecaster | None = None  # this process's (set by `initialize` or `start`)


def initialize(forecaster: Forecaster, parent: int, nice: int) -> None:
    global _forecaster
    die_with(parent)
    os.nice(nice)  # beside a control loop's predictions, the scheduler should favour the serving process
    _forecaster = forecaster


def roll(version: str, bias, x, recent, reference, gains, single: bool) -> Rolled:
    return _forecaster.roll(version, bias, x, recent, reference, gains, single)


def start(runtime: "Runtime", settings, parent: int) -> Offload:
    """The rollout's seam: FASTADAPT_FORECAST_PROCESSES of its own (0: this process's threads)."""
    global _forecaster
    forecaster = Forecaster.of(runtime)
    if not settings.forecast_processes or forecaster is None:
        _forecaster = forecaster
        return Offload(0)
    # No spare: a forecast is answered again from nothing stored, and the pool restarts in a second.
    return Offload(
        settings.forecast_processes,
        initialize,
        (forecaster, parent, settings.adapt_nice),
        settings.adapt_deadline_s,
        settings.adapt_queue_limit,
        spare=False,
        name="forecast processes",
    )


async def forecast_for(
    runtime: "Runtime", rollouts: Offload, person: "CachedUser", fed: bool, x, recent, reference, gains, single=False
) -> tuple[Rolled, "CachedUser", str]:
    """A person's hand under K plans (Rolled), the embedding that answered and the version of the
    model that forecast (Runtime.forecaster says which)."""
    version, bias, user = runtime.forecaster(person, fed)
    return await rollouts.run(roll, version, bias, x, recent, reference, gains, single), user, version
