"""Does this Drake free a Python LeafSystem? `pool.run_pool` replaces its worker processes
every `MAX_TASKS_PER_WORKER` tasks because Drake 1.51.1's bindings do not (every station a
trial builds stays in memory, ~28 MB a rollout). Run this after a Drake upgrade: when it
prints ``freed`` for every case, the recycling is no longer needed for memory.

    python scripts/drake_leak_probe.py
"""

from __future__ import annotations

import gc
import weakref

from pydrake.systems.framework import DiagramBuilder, LeafSystem


class _Empty(LeafSystem):
    pass


class _WithPorts(LeafSystem):
    def __init__(self):
        super().__init__()
        self.DeclareVectorInputPort("u", 1)
        self.DeclareVectorOutputPort("y", 1, self._calc)

    def _calc(self, context, output):
        output.SetFromVector([0.0])


def _alive_after(make) -> bool:
    ref = make()
    gc.collect()
    return ref() is not None


def _alone(cls):
    return weakref.ref(cls())


def _in_diagram(cls):
    builder = DiagramBuilder()
    system = builder.AddSystem(cls())
    builder.Build()
    return weakref.ref(system)


def main() -> int:
    leaks = 0
    for cls in (_Empty, _WithPorts):
        for where, make in (("alone", _alone), ("in a diagram", _in_diagram)):
            alive = _alive_after(lambda make=make, cls=cls: make(cls))
            leaks += alive
            print(f"{cls.__name__.strip('_'):9s} {where:13s} {'LEAKED' if alive else 'freed'}")
    return 1 if leaks else 0


if __name__ == "__main__":
    raise SystemExit(main())
