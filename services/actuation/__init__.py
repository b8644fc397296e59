"""Actuation: commands → smoothing → plate tilt → rigid IK → servo ticks, the servo bus, safety.

``services.actuation.chain`` is pure logic, shared with the simulator so the
learner meets the same chain in simulation as on the rig.
"""
