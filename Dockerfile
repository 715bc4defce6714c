# The MGCN prediction service, for linux/amd64 and linux/arm64 alike (docs/deployment.md):
#   podman build --platform linux/amd64,linux/arm64 --manifest mgcn-service .
# The build stage makes the service's venv from Debian's python3 and gathers what it runs on into /rootfs
# (deploy/image/runtime-root.sh); the image is that folder alone: no shell, no package manager, no pip, no
# compilers, no torch. The bundled models are inside the venv. Every Python package is pinned by constraints.txt.
ARG BASE=debian:bookworm-slim

FROM ${BASE} AS build
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv binutils \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin mgcn
WORKDIR /src
COPY pyproject.toml README.md constraints.txt ./
COPY model ./model
COPY service ./service
RUN python3 -m venv /opt/build \
 && /opt/build/bin/pip install -q --no-cache-dir -c constraints.txt --upgrade pip setuptools wheel \
 && /opt/build/bin/pip wheel -q --no-cache-dir --no-deps --no-build-isolation --wheel-dir /wheels . \
 && python3 -m venv --without-pip /opt/mgcn \
 && /opt/build/bin/pip --python /opt/mgcn/bin/python install -q --no-cache-dir --no-compile -c constraints.txt \
      /wheels/*.whl
# What the service never loads: onnxruntime's C library (its Python binding carries its own copy), its model
# tools and the packages only those import, numpy's tests; and the debug symbols uvloop and httptools ship
# (12 MB). Then bytecode for what is left: a read-only root cannot write it at start.
RUN site=$(/opt/mgcn/bin/python -c 'import sysconfig; print(sysconfig.get_path("purelib"))') \
 && /opt/build/bin/pip --python /opt/mgcn/bin/python uninstall -q -y protobuf flatbuffers packaging \
 && rm -rf "$site"/onnxruntime/capi/libonnxruntime.so.* "$site"/onnxruntime/tools \
           "$site"/onnxruntime/transformers "$site"/onnxruntime/quantization "$site"/onnxruntime/backend \
 && find "$site"/numpy -type d -name tests -prune -exec rm -rf {} + \
 && strip --strip-debug "$site"/uvloop/*.so "$site"/httptools/parser/*.so \
 && /opt/mgcn/bin/python -m compileall -q -j 0 "$site" >/dev/null
COPY deploy/image/runtime-root.sh /usr/local/bin/
RUN sh /usr/local/bin/runtime-root.sh /rootfs

FROM scratch
COPY --from=build /rootfs /
# Inside the container the service binds all interfaces; outside, publish the port where it should be seen.
# onnxruntime's telemetry client is never started.
ENV PATH=/opt/mgcn/bin:/usr/bin \
    ORT_DISABLE_TELEMETRY=1 \
    MGCN_HOST=0.0.0.0 \
    MGCN_PORT=8000 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1
USER 10001
EXPOSE 8000
STOPSIGNAL SIGTERM
# the probe reads MGCN_HOST and MGCN_PORT through the service's settings, so it follows a changed address; it
# starts a Python process, which takes seconds on a small board whose cores the model keeps busy
HEALTHCHECK --interval=10s --timeout=10s --start-period=30s --retries=3 \
  CMD ["/opt/mgcn/bin/python", "-m", "service.process.healthcheck"]
ENTRYPOINT ["/opt/mgcn/bin/mgcn-serve"]
