"""The floor everything stands on: schemas, topics, bus helpers, config, kinematics, reward, clock.

Nothing here imports a service.
"""
