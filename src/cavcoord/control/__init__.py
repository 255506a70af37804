"""CAV control: energy-optimal trajectories, the merging-time schedule, zone coordinators.

Everything here is pure (numbers and arrays, no SUMO), so it is tested against theory alone.
"""
