"""The data contract's names: the input groups of one timestep and its target."""


class ContractError(ValueError):
    """Input that breaks a documented contract (a dataset, a checkpoint); the message says what."""


INPUTS = ("state", "robot", "human")  # what a prediction reads, in this order
TARGET = "next_human"  # the handle position one timestep later, as wide as `human`
GROUPS = (*INPUTS, TARGET)


def width_of(group: str, dims: dict[str, int]) -> int:
    """Columns of `group` given the input dims ({state, robot, human})."""
    return dims["human" if group == TARGET else group]
