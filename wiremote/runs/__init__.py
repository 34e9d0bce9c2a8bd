"""Run directories: their one format (`layout`), the writer (whole-line CSV) and the one reader of
every mode (simulated, real-time, soak, collected).
"""
