"""Moved to ``fgcloud.runner.outputs``, a name that says what it holds (issue 30, item 4).

This alias is the same module object, so old imports (private names too) and monkeypatches keep working; it goes
after one release, once nothing imports it.
"""

import sys

from fgcloud.runner import outputs as _module

sys.modules[__name__] = _module
