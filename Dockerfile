# One image for every safeform process (sim, coordinator, robots); docker-compose.yml picks
# the command. The Zenoh router is the official eclipse/zenoh image, not this one.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app
# .dockerignore keeps runs, virtualenvs and caches out of the build context.
COPY . /app
RUN pip install . \
 && python -c "import zenoh, osqp, mcap, coordinator, agent, sim, protocol"

# Commands are relative to /app (scenarios/...); records go to the /runs volume.
VOLUME ["/runs"]
CMD ["safeform", "--help"]
