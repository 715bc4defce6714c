"""HTTP and websocket interfaces of the service."""
