"""The plant emulator: the robot the controller cannot see.

Truth dynamics (:mod:`plant_emulator.dynamics`), emulated drives and sensors, scenarios, and
the CAN node that serves them. Must not import :mod:`controller`.
"""
