"""2-D haptic air hockey with robot guidance and a population of simulated users."""

from airhockey.simulate import Drift, Population, simulate_population
from airhockey.users import UserParams, sample_users

__all__ = ["Drift", "Population", "UserParams", "sample_users", "simulate_population"]
