"""How long the processes of a run wait for each other: one definition for the CLI, the orchestrator, the world,
the agents and the reservation service (no Zenoh import here, so the CLI can read them cheaply)."""

START_TIMEOUT = 300.0  # s the world waits for every agent and the reservation service to become live
AGENT_TIMEOUT = 300.0  # lockstep: the cap, s the world waits for a live robot's answer before it counts as dead
WORLD_WAIT = 120.0  # s an agent or the service started on its own waits for the world to serve the run
PARENT_ENV = "VORONAV_PARENT_PID"  # set by the orchestrator in its children: its pid (tools/signals.py, world/bus.py)
