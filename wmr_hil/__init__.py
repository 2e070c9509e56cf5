"""``wmr-hil run``: starts the plant emulator and the controller as two OS processes on one
bus and supervises them. Imports neither process package at run time beyond what it needs to
resolve the run's configuration.
"""
