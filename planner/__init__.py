"""Planner: motion and actuator models, the optimal-control problem, AM and joint SCP, MPC.

Pure computation: numbers in, numbers out. Imports nothing from drive/, sysid/ or python-can."""
