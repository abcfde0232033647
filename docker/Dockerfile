# One image for every qspm process; the command picks the service (docker/compose.yaml).
# Built offline: FROM the local Debian base (docker/base-image.sh), the project and its
# dependencies from the host-built wheelhouse in the build context (docker/build.sh).
ARG BASE_IMAGE=qspm-base:bookworm
FROM ${BASE_IMAGE} AS install
COPY wheelhouse/ /tmp/wheelhouse/
RUN python3 -m venv /opt/qspm \
 && /opt/qspm/bin/pip install --quiet --no-index --find-links /tmp/wheelhouse qspm

# The wheelhouse stays in the install stage: only the installed environment is copied.
FROM ${BASE_IMAGE}
COPY --from=install /opt/qspm /opt/qspm

ENV PATH=/opt/qspm/bin:$PATH \
    QSPM_CACHE_DIR=/var/cache/qspm \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1
# The A3 cache, the time fields and every compiled kernel, at build time: a container is
# ready in seconds, not after a 20 s aspect build and a minute of compilation.
RUN qspm --quiet aspect build --warm

WORKDIR /var/lib/qspm
ENTRYPOINT ["/usr/bin/tini", "--"]
CMD ["qspm", "--help"]
