"""`conga bench`: benchmarks of the fleet, each measured side by side with its reference in one run.

One module per benchmark (``latency``, ``rate``, ``scale``, ``lockstep``, ``distribution``,
``claim``, ``laws``, ``lease``); each exposes ``run(ctx)`` returning a Table (or a list of them).
:mod:`.runner` runs them in order, prints the tables and writes ``bench/results.json``.
:mod:`.fleet` runs the real fleet (through :mod:`.fleet_child`, a launcher that also samples
``/proc``, observes commands and profiles); :mod:`.zenoh_floor` is the raw Zenoh ping-pong the
fleet's latency is compared with; :mod:`.agent_host` hosts several agents in one process (the
"fewer processes" experiment).
"""
