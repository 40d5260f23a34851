"""Data the service tests send, cut from the small simulated population."""

import numpy as np


def support_of(d, user, n=300, offset=0):
    """`n` rows of one person as a JSON support set (lists), from row `offset` of theirs."""
    rows = np.flatnonzero(d.user == user)[offset : offset + n]
    return {k: getattr(d, k)[rows].tolist() for k in ("state", "robot", "human", "next_human")}
