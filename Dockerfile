# The MGCN prediction service: a wheel built in one stage, installed into a venv in a slim runtime stage.
# No compilers, no torch in the runtime image; the bundled models are inside the wheel.
ARG BASE=debian:bookworm-slim

FROM ${BASE} AS build
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml README.md constraints.txt ./
COPY model ./model
COPY service ./service
RUN python3 -m venv /opt/build \
 && /opt/build/bin/pip install --no-cache-dir --upgrade pip setuptools wheel \
 && /opt/build/bin/pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

FROM ${BASE} AS runtime
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv \
 && rm -rf /var/lib/apt/lists/*
COPY --from=build /wheels /wheels
COPY --from=build /src/constraints.txt /wheels/constraints.txt
RUN python3 -m venv /opt/mgcn \
 && /opt/mgcn/bin/pip install --no-cache-dir --no-compile -c /wheels/constraints.txt /wheels/*.whl \
 && rm -rf /wheels \
 && useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin mgcn
# Inside the container the service binds all interfaces; outside, publish the port where it should be seen.
ENV MGCN_HOST=0.0.0.0 \
    MGCN_PORT=8000 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1
USER 10001
EXPOSE 8000
STOPSIGNAL SIGTERM
# the probe reads MGCN_PORT through the service's settings, so it follows a changed port
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
  CMD ["/opt/mgcn/bin/python", "-m", "service.process.healthcheck"]
ENTRYPOINT ["/opt/mgcn/bin/mgcn-serve"]
