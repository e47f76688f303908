"""`python -m pvrkit_collect ray-run --plan PLAN.json [--address A | --num-cpus N]`: runs a
study's work items as Ray tasks, for `pvrkit study run --executor ray` (src/executor/ray.rs
writes the plan and reads what this prints).

Each item is one Ray task that runs `pvrkit study run STUDY --item ID` as a subprocess, its
output kept in `<out>/logs/ray/<id>.log`. An item is submitted once every item it needs has
finished, with the CPUs the plan gives it; Ray runs as many at once as the cluster has room for.

- A task whose worker or node dies, or whose `pvrkit` is killed by a signal, is retried (Ray's
  task retries, up to the plan's `max_retries`); items write their outputs atomically and skip
  finished work, so a retry redoes only what was not finished. The `pvrkit` under a task dies
  with the task's worker (PVRKIT_DIE_WITH_PARENT, src/parent.rs).
- An item that fails (its `pvrkit` exits with an error: bad input, missing weights) fails once;
  the items that need it are not run, every other item goes on.
- Before anything runs, a probe task on every node checks that it sees the study's output
  directory (shared storage); nodes that do not are named and nothing is submitted.
- Ctrl-C (or SIGTERM) cancels the submitted tasks; the study resumes with the same command.

Stdout carries one JSON event per line (`cluster`, `submitted`, `finished`, `failed`,
`blocked`, `cancelled`); `<out>/.ray-run.json` holds every item's state and node for
`pvrkit study status`.
"""

from __future__ import annotations

import datetime
import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

from .errors import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, UsageError

#: Seconds a node's storage probe may take before the node counts as unable to see `out`.
PROBE_TIMEOUT_S = 60.0
#: Seconds to wait for a TCP connection to --address before calling it unreachable.
CONNECT_TIMEOUT_S = 5.0
#: How often the status file is refreshed while tasks run.
REFRESH_S = 2.0
#: The first line of each attempt of an item in its log (an item retried has several).
TASK_HEADER = "[ray task] "


def add_parser(commands) -> None:
    parser = commands.add_parser("ray-run", help="run a study's work items as Ray tasks (pvrkit study run --executor ray)")
    parser.add_argument("--plan", required=True, type=Path, help="JSON written by `pvrkit study run --executor ray`")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--address", help="the Ray cluster: auto, HOST:PORT or ray://HOST:PORT (default: a local Ray for this run)")
    where.add_argument("--num-cpus", type=int, help="CPUs of the local Ray (default: all)")
    parser.set_defaults(run=run)


class ChildKilled(Exception):
    """The item's `pvrkit` was killed by a signal (not an error of its own): retried."""


def item_log(logs: str, item_id: str) -> Path:
    return Path(logs) / f"{item_id}.log"


def _run_item(argv: list[str], cwd: str, env: dict[str, str], log_path: str) -> dict:
    """The body of every item's Ray task (runs on a worker, on any node)."""
    import ray

    node = socket.gethostname()
    path = Path(log_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # The Ray node it runs on: hostnames repeat where one machine runs several nodes.
    node_id = ray.get_runtime_context().get_node_id()
    environment = {**os.environ, **env, "PVRKIT_DIE_WITH_PARENT": str(os.getpid()), "PVRKIT_RAY_NODE_ID": node_id}
    with path.open("ab") as log:
        stamp = datetime.datetime.now().isoformat(timespec="seconds")
        log.write(f"{TASK_HEADER}{stamp} on {node} (worker pid {os.getpid()}): {' '.join(argv)}\n".encode())
        log.flush()
        process = subprocess.run(
            argv, cwd=cwd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=environment
        )
    if process.returncode < 0:
        raise ChildKilled(f"{argv[0]} was killed by signal {-process.returncode} on {node}")
    return {"returncode": process.returncode, "node": node, "tail": _tail(path)}


def _probe(path: str, token: str) -> tuple[str, str | None]:
    """On one node: (hostname, None) if it reads `token` from `path`, else why not."""
    node = socket.gethostname()
    try:
        found = Path(path).read_text()
    except OSError as error:
        return node, f"cannot read {path}: {error.strerror}"
    return node, None if found == token else f"{path} holds something else (another directory of the same name?)"


def _tail(path: Path, lines: int = 3) -> str:
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return " | ".join(text[-lines:])


class Events:
    """One JSON object per line on stdout; a reader that went away (its pvrkit was stopped)
    is no reason to stop the run's bookkeeping."""

    def __init__(self) -> None:
        self.open = True

    def emit(self, event: str, **fields) -> None:
        if not self.open:
            return
        try:
            print(json.dumps({"event": event, **fields}), flush=True)
        except BrokenPipeError:
            self.open = False


def connect(ray, args) -> None:
    """ray.init for --address (checked for reachability first: no hang) or a local Ray."""
    if args.address is None:
        ray.init(num_cpus=args.num_cpus, include_dashboard=False, log_to_driver=False, configure_logging=False)
        return
    address = args.address
    if address != "auto":
        host, _, port = address.removeprefix("ray://").rpartition(":")
        if not host or not port.isdigit():
            raise UsageError(f"--address {address}: expected auto, HOST:PORT or ray://HOST:PORT")
        try:
            socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
        except OSError as error:
            raise UsageError(f"cannot reach the Ray cluster at {address}: {error.strerror or error}") from None
    try:
        ray.init(address=address, log_to_driver=False, configure_logging=False)
    except (ConnectionError, RuntimeError, ValueError) as error:
        raise UsageError(f"cannot connect to the Ray cluster at {address}: {error}") from None


def check_shared_storage(ray, out: Path) -> list[str]:
    """Every alive node must see `out`: a token file written here, read by a task pinned to each
    node. Returns the nodes' hostnames; raises naming those that cannot see it."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    probe = ray.remote(num_cpus=0, max_retries=0)(_probe)
    out.mkdir(parents=True, exist_ok=True)
    token_path = out / f".ray-probe-{uuid.uuid4().hex}"
    token = uuid.uuid4().hex
    token_path.write_text(token)
    try:
        nodes = [node for node in ray.nodes() if node.get("Alive")]
        refs = {
            probe.options(scheduling_strategy=NodeAffinitySchedulingStrategy(node["NodeID"], soft=False)).remote(
                str(token_path), token
            ): node
            for node in nodes
        }
        ready, late = ray.wait(list(refs), num_returns=len(refs), timeout=PROBE_TIMEOUT_S)
        problems, hostnames = [], []
        for ref in ready:
            hostname, problem = ray.get(ref)
            hostnames.append(hostname)
            if problem:
                problems.append(f"{hostname} ({refs[ref]['NodeManagerAddress']}): {problem}")
        problems += [f"{refs[ref]['NodeManagerAddress']}: no answer in {PROBE_TIMEOUT_S:.0f} s" for ref in late]
    finally:
        token_path.unlink(missing_ok=True)
    if problems:
        raise UsageError(
            f"the study's output directory {out} must be on storage every Ray node sees (NFS or "
            "similar); these nodes do not see it:\n  " + "\n  ".join(problems)
        )
    return sorted(hostnames)


class Run:
    """The items' states, what to submit next, and the status file."""

    def __init__(self, plan: dict, nodes: list[str]) -> None:
        self.plan = plan
        self.items = {item["id"]: item for item in plan["items"]}
        self.state = {item_id: "left" for item_id in self.items}
        self.node: dict[str, str] = {}
        self.reason: dict[str, str] = {}
        self.nodes = nodes

    def ready(self) -> list[str]:
        return [
            item_id
            for item_id, item in self.items.items()
            if self.state[item_id] == "left" and all(self.state.get(need) == "done" for need in item["needs"])
        ]

    def block_dependents(self, failed: str) -> list[tuple[str, str]]:
        """Marks every item that needs `failed`, directly or not, as blocked."""
        blocked, frontier = [], [failed]
        while frontier:
            need = frontier.pop()
            for item_id, item in self.items.items():
                if self.state[item_id] == "left" and need in item["needs"]:
                    self.state[item_id] = "blocked"
                    blocked.append((item_id, failed))
                    frontier.append(item_id)
        return blocked

    def refresh_running(self) -> None:
        """A submitted item whose log has its header is running, on the node the header names."""
        for item_id, state in self.state.items():
            if state != "submitted":
                continue
            try:
                with item_log(self.plan["logs"], item_id).open() as log:
                    header = log.readline()
            except OSError:
                continue
            if header.startswith(TASK_HEADER) and " on " in header:
                self.state[item_id] = "running"
                self.node[item_id] = header.split(" on ", 1)[1].split(" ", 1)[0]

    def write_status(self) -> None:
        status = {
            "updated": time.time(),
            "nodes": self.nodes,
            "items": {
                item_id: {
                    "stage": self.items[item_id]["stage"],
                    "state": state,
                    "node": self.node.get(item_id),
                    "reason": self.reason.get(item_id),
                }
                for item_id, state in self.state.items()
            },
        }
        path = Path(self.plan["status_file"])
        temp = path.with_name(path.name + ".tmp")
        temp.write_text(json.dumps(status, indent=1) + "\n")
        temp.replace(path)


def run(args) -> int:
    try:
        import ray
    except ImportError:
        raise UsageError(
            "the ray executor needs Ray in pvrkit's Python: .venv/bin/pip install -r python/requirements-ray.txt"
        ) from None
    try:
        plan = json.loads(args.plan.read_text())
    except (OSError, ValueError) as error:
        raise UsageError(f"{args.plan}: not a Ray plan ({error})") from None
    missing = [key for key in ("items", "logs", "status_file", "out") if key not in plan]
    if missing:
        raise UsageError(f"{args.plan}: not a Ray plan (no {', '.join(missing)})")

    signal.signal(signal.SIGTERM, signal.default_int_handler)
    events = Events()
    connect(ray, args)
    try:
        nodes = check_shared_storage(ray, Path(plan["out"]))
        events.emit("cluster", nodes=nodes, cpus=ray.cluster_resources().get("CPU", 0.0))
        return schedule(ray, plan, nodes, events)
    finally:
        ray.shutdown()


def schedule(ray, plan: dict, nodes: list[str], events: Events) -> int:
    task = ray.remote(max_retries=int(plan.get("max_retries", 3)), retry_exceptions=[ChildKilled])(_run_item)
    state = Run(plan, nodes)
    pending: dict = {}
    try:
        while True:
            for item_id in state.ready():
                item = state.items[item_id]
                ref = task.options(num_cpus=item["num_cpus"], num_gpus=item["num_gpus"], name=item_id).remote(
                    item["argv"], item["cwd"], item["env"], str(item_log(plan["logs"], item_id))
                )
                pending[ref] = item_id
                state.state[item_id] = "submitted"
                events.emit("submitted", id=item_id)
            state.refresh_running()
            state.write_status()
            if not pending:
                break
            finished, _ = ray.wait(list(pending), num_returns=1, timeout=REFRESH_S)
            for ref in finished:
                item_id = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as error:  # retries used up: a worker or node kept dying
                    first_line = (str(error).strip().splitlines() or [type(error).__name__])[0]
                    result = {"returncode": None, "node": state.node.get(item_id, "?"), "tail": first_line}
                state.node[item_id] = result["node"]
                if result["returncode"] == 0:
                    state.state[item_id] = "done"
                    events.emit("finished", id=item_id, node=result["node"])
                    continue
                state.state[item_id] = "failed"
                reason = result["tail"] or f"exit code {result['returncode']}"
                state.reason[item_id] = reason
                events.emit("failed", id=item_id, reason=reason)
                for blocked, need in state.block_dependents(item_id):
                    events.emit("blocked", id=blocked, failed_need=need)
    except KeyboardInterrupt:
        for ref, item_id in pending.items():
            ray.cancel(ref, force=True)
            state.state[item_id] = "cancelled"
        state.write_status()
        events.emit("cancelled", left=len(pending))
        print(f"interrupted: {len(pending)} running item(s) cancelled; run the study again to resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_OK if all(s == "done" for s in state.state.values()) else EXIT_FAILED
