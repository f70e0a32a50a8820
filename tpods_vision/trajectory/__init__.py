"""Optimal transfers of a TPODS module: indirect (PMP + TPBVP) and direct methods."""
