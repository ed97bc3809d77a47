"""robosteer serve-actor: an actor behind the openpi policy-server protocol."""

from __future__ import annotations

from typing import Optional

import typer

from robosteer.cli.common import app, console
from robosteer.errors import RobosteerError


@app.command("serve-actor")
def serve_actor(
    actor: str = typer.Option("grounded", "--actor", help="Registered actor to serve (grounded)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Bind address (127.0.0.1: this machine only)."),
    port: int = typer.Option(8000, "--port", min=0, max=65535),
    api_key: Optional[str] = typer.Option(None, "--api-key", help="Require 'Authorization: Api-Key KEY'."),
    max_message_mb: float = typer.Option(16.0, "--max-message-mb", min=0.001),
) -> None:
    """Serve an actor over the openpi policy-server protocol (websocket + msgpack arrays, never pickle)."""
    from robosteer.actors.server import ActorServer

    srv = ActorServer(actor, host, port, api_key, int(max_message_mb * (1 << 20)))
    console.print(f"serving actor {actor!r} on ws://{host}:{port} (Ctrl-C stops)")
    try:
        srv.serve_forever()
    except OSError as e:  # the port is taken, or the address is not this machine's
        raise RobosteerError(f"cannot serve on {host}:{port}: {e.strerror or e}") from None
    except KeyboardInterrupt:
        pass
