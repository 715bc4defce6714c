"""The container's HEALTHCHECK: /healthz on the port the settings give (MGCN_PORT), so it follows the setting."""

from __future__ import annotations

import sys
import urllib.request

from service.settings import Settings


def main() -> None:
    url = f"http://127.0.0.1:{Settings().port}/healthz"
    try:
        with urllib.request.urlopen(url, timeout=2) as response:
            sys.exit(0 if response.status == 200 else 1)
    except OSError as error:
        sys.exit(f"{url}: {error}")


if __name__ == "__main__":
    main()
