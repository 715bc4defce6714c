"""WS /v1/stream: its messages, its binary codec and the connection state machine."""
