"""Suite-wide test policy: netem's (netem/tests/conftest.py: the hypothesis profiles, no reruns),
for every test here too."""

import netem.tests.conftest  # noqa: F401  (loads the hypothesis profile, for every test)
from tests.scenarios import sim  # noqa: F401  (the `sim` fixture, for every test package)
