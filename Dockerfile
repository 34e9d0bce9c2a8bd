# One image for every wiremote service: camera, controller, robot, the link proxies, collect.
#
# The project is installed from wheels in the build context (wheels/, made by `make wheels`),
# so the build itself needs no network: any base with Python 3.11 and venv works, e.g. the
# official image (the default) or a local one: --build-arg BASE=localhost/wiremote-base:bookworm.
ARG BASE=python:3.11-slim
FROM ${BASE}
COPY wheels/ /tmp/wheels/
RUN python3 -m venv /opt/wiremote \
    && /opt/wiremote/bin/python -m pip install --no-index --find-links /tmp/wheels --no-cache-dir 'wiremote[metrics]' \
    && rm -rf /tmp/wheels
ENV PATH=/opt/wiremote/bin:$PATH PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1
WORKDIR /runs
ENTRYPOINT ["wiremote"]
CMD ["--help"]
