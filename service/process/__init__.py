"""The process: mgcn-serve, its worker processes and the container health check."""
