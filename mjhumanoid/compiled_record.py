"""Numba records: named bundles of arrays and scalars that compiled kernels take as one argument.

A kernel called with a dozen array arguments spends a microsecond or more unboxing them, on every call; in the
environment's per-step path that added up to a tenth of the step. A record (numba's ``StructRef``) holding the
same arrays unboxes in about a quarter of a microsecond, and compiled code reads its fields by name. The arrays
are shared, not copied: writing into one in place is seen by the kernels, rebinding the Python name is not.

Define one with a ``StructRefProxy`` subclass and :func:`compiled_record`, and build instances from compiled
code (a ``numba.njit(cache=True)`` function returning ``Proxy(*fields)``), so that nothing is recompiled per
process.
"""

from __future__ import annotations

from numba.core import types
from numba.experimental import structref

__all__ = ["compiled_record"]


def compiled_record(proxy: type[structref.StructRefProxy], fields: tuple[str, ...]) -> None:
    """Make ``proxy`` the Python face of a numba record type with ``fields`` (read and written in compiled code;
    Python sees none of them, but may set attributes of its own on an instance)."""

    class RecordType(types.StructRef):
        def preprocess_fields(self, fields):
            return tuple((name, types.unliteral(typ)) for name, typ in fields)

    # Importable as proxy.record_type: numba's cache pickles the type by reference, and a class pickled by
    # value would come back as a new, unregistered type whose fields compiled code cannot read.
    RecordType.__name__ = "record_type"
    RecordType.__qualname__ = f"{proxy.__qualname__}.record_type"
    RecordType.__module__ = proxy.__module__
    proxy.record_type = RecordType
    structref.register(RecordType)
    structref.define_proxy(proxy, RecordType, list(fields))
