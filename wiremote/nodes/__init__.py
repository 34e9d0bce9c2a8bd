"""The sans-IO nodes: the five-step pipeline and its cuts, camera, controller and robot, clocks,
messages, events and send strategies. Inputs carry `now`; outputs are datagrams, events, a deadline.
"""
