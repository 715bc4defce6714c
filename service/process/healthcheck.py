"""The container's HEALTHCHECK: /healthz where the settings say the server listens (MGCN_HOST, MGCN_PORT)."""

from __future__ import annotations

import sys
import urllib.request

from service.settings import Settings

WILDCARDS = {"0.0.0.0": "127.0.0.1", "::": "::1", "": "127.0.0.1"}  # every interface: loopback is one of them


def probe_url(settings: Settings) -> str:
    """The /healthz URL of a server bound as `settings` say: a wildcard bind on loopback, an address as it is."""
    host = WILDCARDS.get(settings.host, settings.host)
    return f"http://{f'[{host}]' if ':' in host else host}:{settings.port}/healthz"


def main() -> None:
    url = probe_url(Settings())
    try:
        with urllib.request.urlopen(url, timeout=2) as response:
            sys.exit(0 if response.status == 200 else 1)
    except OSError as error:
        sys.exit(f"{url}: {error}")


if __name__ == "__main__":
    main()
