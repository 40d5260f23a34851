"""Dataset generation from the air-hockey simulator (the one place models/ imports airhockey)."""

import numpy as np

from airhockey import Plans, Sensors, simulate_population
from airhockey import table as T
from research.data import Dataset

# How the state follows the hand over a forecast (models/horizon.py, Kinematics): the paddle is the
# handle mapped onto the table; the opponent and the puck glide at their current velocity.
KINEMATICS = {
    "dt": T.DT,
    "hand_position": [0, 1],
    "hand_velocity": [2, 3],
    "scale": T.HANDLE_SCALE,
    "origin": list(T.HANDLE_ORIGIN),
    "gliding": [[[4, 5], [6, 7]], [[8, 9], [10, 11]]],
}
STATE_NAMES = [f"{obj}_{q}_{ax}" for obj in ("paddle", "opponent", "puck") for q in ("pos", "vel") for ax in "xy"]


def simulate_dataset(
    n_users=20, seed=0, trials=(80, 88), progress=None, sensors: Sensors | None = None, plans: Plans | None = None
) -> Dataset:
    pop = simulate_population(
        n_users=n_users, seed=seed, trials=trials, progress=progress, sensors=sensors, plans=plans
    )
    noise = [pop.noise_floor_mse[pop.user == u].mean(0).tolist() for u in range(n_users)]
    meta = {
        "source": "airhockey simulator",
        "seed": seed,
        "trials": list(trials),
        "sampling_rate_hz": 1 / T.DT,
        "groups": {
            "state": {"names": STATE_NAMES, "units": "m (table frame), m/s"},
            "robot": {"names": ["force_x", "force_y"], "units": "N on the handle"},
            "human": {"names": ["handle_x", "handle_y"], "units": "m (device frame)"},
            "next_human": {"names": ["handle_x", "handle_y"], "units": "m, one timestep later"},
        },
        # The truth behind each simulated person: for the oracle and the analysis, never for methods.
        "true_user_params": pop.users.to_records(),
        "noise_floor_mse": noise,
        **({"sensors": sensors.to_dict()} if sensors else {}),
        **({"plans": plans.to_dict()} if plans else {}),
        "kinematics": KINEMATICS,
    }
    return Dataset(
        state=pop.state,
        robot=pop.robot,
        human=pop.human,
        next_human=pop.next_human,
        user=pop.user.astype(np.int64),
        episode=pop.episode.astype(np.int64),
        meta=meta,
        reference=pop.reference,
        guide_gains=pop.guide_gains,
        plan_step=pop.plan_step.astype(np.int64),
    )


def hidden_intent(d: Dataset) -> np.ndarray:
    """Each row's hidden equilibrium-point offset (equilibrium point minus handle, device frame),
    which no method sees: the simulated dataset is simulated again from its seed."""
    if "true_user_params" not in d.meta:
        raise ValueError("not a simulated dataset: it has no true_user_params")
    trials = tuple(d.meta.get("trials", (80, 88)))  # datasets from before `trials` was recorded used the default
    sensors = Sensors(**d.meta["sensors"]) if "sensors" in d.meta else None
    pop = simulate_population(len(d.meta["true_user_params"]), d.meta["seed"], trials, sensors=sensors)
    if not np.array_equal(pop.human, d.human):
        raise ValueError("simulating the dataset's seed again does not reproduce it (other trial counts?)")
    return pop.intent_offset
