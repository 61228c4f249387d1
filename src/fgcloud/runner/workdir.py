"""Moved to ``fgcloud.workdir`` (a leaf module: the low layers use it, and must not import the runner).

This alias is the same module object, so old imports and monkeypatches keep working; it goes once nothing
imports it (the import-layer check in .ci/run then forbids it).
"""

import sys

from fgcloud import workdir as _module

sys.modules[__name__] = _module
