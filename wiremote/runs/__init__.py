"""Run directories: their one format, the writer (whole-line CSV) and the one reader of every mode
(simulated, real-time, soak, collected).
"""
