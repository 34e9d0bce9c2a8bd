"""Run directories: their format (layout), the writer, and the one reader every mode and command uses."""
