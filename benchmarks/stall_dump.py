"""fleet-controller with a stall recorder: ``python benchmarks/stall_dump.py FILE [fleet-controller args]``.

Every tick and every batch of samples the loop handles re-arms :func:`faulthandler.dump_traceback_later`;
a loop that does neither for :data:`STALL_S` has the stacks of all its threads written to FILE (again
every STALL_S while it stays stalled). faulthandler's timer is a C thread that needs no GIL, so the
dump shows where each thread is even when one of them holds the GIL. For ``bench_scale.py
--stall-dumps``: the busy runs' rare 0.2-1 s stalls, whose cause the log alone does not show.
"""

from __future__ import annotations

import faulthandler
import sys

#: A loop quiet for this long is dumped [s] (it ticks every 0.1 s and handles samples every few ms;
#: the stalls seen beside busy processes were 0.24-0.95 s).
STALL_S = 0.15


def main() -> int:
    import fleet.run.loop as loop
    from fleet.cli.controller import main as controller

    out = open(sys.argv[1], "w")  # faulthandler writes to it until the process ends

    running = [False]  # armed only while the ticks run: the stop and shutdown pump samples too, then exit

    def armed(method):
        def wrapper(self, *args, **kwargs):
            if running[0]:
                faulthandler.dump_traceback_later(STALL_S, repeat=True, file=out)
            return method(self, *args, **kwargs)
        return wrapper

    loop.ControlLoop._tick = armed(loop.ControlLoop._tick)
    loop.ControlLoop.handle_all = armed(loop.ControlLoop.handle_all)
    run = loop.ControlLoop.run_ticks  # both runners' running phase

    def run_and_disarm(self, *args, **kwargs):
        running[0] = True
        try:
            return run(self, *args, **kwargs)
        finally:
            running[0] = False
            faulthandler.cancel_dump_traceback_later()

    loop.ControlLoop.run_ticks = run_and_disarm
    return controller(sys.argv[2:])


if __name__ == "__main__":
    sys.exit(main())
