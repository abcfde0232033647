# One image for every qspm process; the command picks the service (docker/compose.yaml).
# Built offline on the dependencies' image (docker/Dockerfile.deps, itself on the local
# Debian base of docker/base-image.sh), with qspm's wheel from the host (docker/build.sh).
ARG DEPS_IMAGE
FROM ${DEPS_IMAGE}
COPY wheelhouse/ /tmp/wheelhouse/
RUN /opt/qspm/bin/pip install --quiet --no-index --no-deps /tmp/wheelhouse/qspm-*.whl && rm -rf /tmp/wheelhouse

ENV PATH=/opt/qspm/bin:$PATH \
    QSPM_CACHE_DIR=/var/cache/qspm \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1
# The A3 cache and the time fields (built on the host, checked here) and every compiled
# kernel, at build time: a container is ready in seconds, not after a 20 s aspect build and
# a minute of compilation.
COPY cache/ /var/cache/qspm/
RUN qspm --quiet warm

WORKDIR /var/lib/qspm
ENTRYPOINT ["/usr/bin/tini", "--"]
CMD ["qspm", "--help"]
