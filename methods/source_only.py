"""source_only: no online learning. The offline model (trained on the first environment) is evaluated after
every step unchanged; Fig. 3's reference curve and the lower bound of adaptation."""
from methods.base import Method


class SourceOnly(Method):
    name = 'source_only'
    trains = False
    relative_cost = 0.1  # six evaluations
