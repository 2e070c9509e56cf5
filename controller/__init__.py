"""The controller: fixed-rate loop and timing, trajectories, the hierarchical tracker,
baseline controllers and the EKF. Sees the world only through CAN frames; must not import
:mod:`plant_emulator`.
"""
