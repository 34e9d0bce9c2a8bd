"""The physical model: kinematics, wheel slip, reference paths, the control law and the world.

Pure numerics: no clock, socket, file or unseeded randomness (random draws take a Generator).
"""
