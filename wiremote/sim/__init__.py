"""The deterministic simulator: the nodes and the netem link models in virtual time, and a send
strategy against one link model alone (`strategy_loop`).
"""
