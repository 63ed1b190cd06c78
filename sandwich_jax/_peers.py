"""The processes of a multi-process run meet before ``jax.distributed`` starts, and watch each other
while it runs (docs/cluster.md).

Meeting: process 0 listens at the coordinator's port, every other process connects and says who it
is (its id, the process count, its settings), and process 0 answers once all have come, or names
the missing process or the disagreement. Only then does every process start ``jax.distributed`` on
the same port, so the cases in which JAX aborts natively after its timeout (no process 0, a missing
process, differing process counts) end in a :class:`JoinError` instead.

Watching: the connections stay open. One that closes without a goodbye means its process died or
was stopped, and the run stops at once naming it (process 0 tells the others which one), where JAX
would abort after its heartbeat timeout, or at once without a word before the first collective.
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time


class JoinError(RuntimeError):
    """The processes could not meet: no process 0, a missing process, or a disagreement."""


class _Link:
    """One connection, read line by line (one JSON object per line)."""

    def __init__(self, conn: socket.socket):
        self.conn, self.lines = conn, conn.makefile("rb")

    def send(self, msg: dict) -> None:
        try:
            self.conn.sendall((json.dumps(msg) + "\n").encode())
        except OSError:  # its process is gone: its own reader reports it
            pass

    def receive(self, timeout: float | None) -> dict | None:
        """The next message; None at the end of the connection or on a line that is not ours."""
        self.conn.settimeout(timeout)
        try:
            msg = json.loads(self.lines.readline() or "null")
        except ValueError:
            return None
        finally:
            self.conn.settimeout(None)
        return msg if isinstance(msg, dict) else None

    def alive(self) -> bool:
        self.conn.setblocking(False)
        try:
            return self.conn.recv(1, socket.MSG_PEEK) != b""
        except BlockingIOError:
            return True
        except OSError:
            return False
        finally:
            self.conn.setblocking(True)


def _ids(ids) -> str:
    return ("process " if len(ids) == 1 else "processes ") + ", ".join(map(str, ids))


def _disagreement(me: dict, hello: dict, links: dict) -> str | None:
    i, n = hello["process_id"], me["num_processes"]
    if hello["num_processes"] != n:
        return f"process {i} was started for {hello['num_processes']} processes and process 0 for {n}: give every process the same number"
    if i == 0 or i in links and links[i].alive():
        return f"two processes say they are process {i}: give each process its own id, 0..{n - 1}"
    if hello["settings"] != me["settings"]:
        keys = sorted(set(me["settings"]) | set(hello["settings"]))
        diff = ", ".join(
            f"{k} {hello['settings'].get(k)!r} vs {me['settings'].get(k)!r}"
            for k in keys
            if hello["settings"].get(k) != me["settings"].get(k)
        )
        return f"process {i} runs other settings than process 0 ({diff}): start every process with the same settings, only the process id differs"
    return None


def _listen(port: int) -> socket.socket:
    try:
        if socket.has_dualstack_ipv6():
            return socket.create_server(("", port), family=socket.AF_INET6, dualstack_ipv6=True)
        return socket.create_server(("", port))
    except OSError as e:
        raise JoinError(f"process 0 cannot listen on port {port} ({os.strerror(e.errno)}): choose a free port") from None


def _host(port: int, me: dict, timeout_s: int) -> dict[int, _Link]:
    """Process 0: wait for the other processes; their links, by process id."""
    n, links = me["num_processes"], {}
    deadline = time.monotonic() + timeout_s
    with _listen(port) as server:
        try:
            while len(links) < n - 1:
                if time.monotonic() >= deadline:
                    missing = [i for i in range(1, n) if i not in links or not links[i].alive()]
                    raise JoinError(
                        f"{_ids(missing)} of {n} did not connect within {timeout_s} s: start every process, or raise the timeout"
                    )
                server.settimeout(deadline - time.monotonic())
                try:
                    link = _Link(server.accept()[0])
                except TimeoutError:
                    continue
                try:
                    hello = link.receive(max(0.1, deadline - time.monotonic()))
                except OSError:
                    hello = None
                if not hello or not {"process_id", "num_processes", "settings"} <= hello.keys():
                    link.conn.close()  # not one of ours, or gone at once: keep waiting
                    continue
                if why := _disagreement(me, hello, links):
                    link.send({"error": why})
                    raise JoinError(why)
                links[hello["process_id"]] = link
        except JoinError as e:
            for link in links.values():
                link.send({"error": str(e)})
            raise
    for link in links.values():
        link.send({"ok": True})
    return links


def _join(host: str, port: int, me: dict, timeout_s: int) -> _Link:
    """Any other process: connect to process 0 (retrying until the timeout) and wait for its answer."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            link = _Link(socket.create_connection((host, port), timeout=1.0))
            break
        except OSError:
            if time.monotonic() >= deadline:
                raise JoinError(
                    f"no process 0 answered within {timeout_s} s: start process 0 with the same coordinator, or check the host and port"
                ) from None
            time.sleep(0.2)
    link.send(me)
    try:
        reply = link.receive(timeout_s + 2.0)  # process 0 answers within the timeout of its own start
    except TimeoutError:
        raise JoinError(f"process 0 did not answer within {timeout_s} s (is another program listening at that port?)") from None
    except OSError:
        reply = None
    if reply is None:
        raise JoinError("process 0 closed the connection without answering (another program listens at that port, or process 0 stopped)")
    if "error" in reply:
        raise JoinError(reply["error"])
    return link


class Watch:
    """The open links of this process to the others; ``on_lost(message)`` is called once, from a
    reader thread, when one of them closes without a goodbye."""

    def __init__(self, me: int, n: int, links: dict[int, _Link], on_lost):
        self.me, self.n, self.links, self.on_lost = me, n, links, on_lost
        self.finished: set[int] = set()
        self.ended = threading.Event()  # a goodbye or the end of a connection (waited on only where the one link is to process 0)
        self.leaving = False
        self.lock = threading.Lock()
        for i, link in links.items():
            threading.Thread(target=self._read, args=(i, link), name=f"sandwich_jax-peer-{i}", daemon=True).start()

    def _read(self, i: int, link: _Link) -> None:
        try:
            while (msg := link.receive(None)) is not None:
                if msg.get("done"):
                    self.finished.add(i)
                    self.ended.set()
                elif "lost" in msg:
                    self._lost(msg["lost"])
        except OSError:
            pass
        self.ended.set()
        if i not in self.finished:
            self._lost(i)

    def _lost(self, i: int) -> None:
        with self.lock:
            if self.leaving:
                return
            self.leaving = True
        for link in self.links.values():  # process 0 tells the others which process it was
            link.send({"lost": i})
        self.on_lost(f"process {i} of {self.n} stopped (its connection to process {self.me} closed)")

    def leave(self, code: int) -> None:
        """This process ends with exit code ``code``: after 0 the others do not report it as lost,
        and a process other than 0 waits for process 0 to leave too (JAX's service in process 0
        would take it for dead after the heartbeat timeout, while process 0 writes the files)."""
        with self.lock:
            self.leaving = True
        if code == 0:
            for link in self.links.values():
                link.send({"done": True})
            if self.me != 0:
                self.ended.wait()


def meet(coordinator: str, num_processes: int, process_id: int, settings: dict, timeout_s: int, on_lost) -> Watch:
    """Meet the other processes at ``coordinator`` (process 0 listens on its port), then watch them.
    JoinError, within about ``timeout_s`` seconds, if they cannot meet."""
    host, _, port = coordinator.rpartition(":")
    me = {"process_id": process_id, "num_processes": num_processes, "settings": json.loads(json.dumps(settings, default=str))}
    if process_id == 0:
        links = _host(int(port), me, timeout_s)
    else:
        links = {0: _join(host.strip("[]"), int(port), me, timeout_s)}
    return Watch(process_id, num_processes, links, on_lost)
