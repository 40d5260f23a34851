"""2-D haptic air hockey with robot guidance and a population of simulated users."""

from airhockey.sensors import Sensors
from airhockey.simulate import Drift, Plans, Population, simulate_population
from airhockey.users import UserParams, sample_users

__all__ = ["Drift", "Plans", "Population", "Sensors", "UserParams", "sample_users", "simulate_population"]
