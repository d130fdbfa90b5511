# One image for every safeform process (sim, coordinator, robots); docker-compose.yml picks
# the command. The Zenoh router is the official eclipse/zenoh image, of the version
# pyproject.toml pins the client to (tests/unit/coordinator/test_compose.py checks both).
#
# The image holds the wheel, installed, and no source tree: what runs is what a user's
# `pip install` gets, shipped scenarios included (run them by name: `safeform scenarios`).

FROM python:3.11-slim AS wheel
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
# .dockerignore keeps runs, virtualenvs, caches, docs and tests out of the build context.
COPY . /src
RUN pip wheel --no-deps --wheel-dir /wheels .

FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# Every process runs as this user, never root: what the coordinator writes to the
# bind-mounted /runs is owned by this uid on the host (build with
# --build-arg SAFEFORM_UID=$(id -u) to make it yours).
ARG SAFEFORM_UID=1000
RUN groupadd --gid "${SAFEFORM_UID}" safeform \
 && useradd --uid "${SAFEFORM_UID}" --gid safeform --create-home --shell /usr/sbin/nologin safeform \
 && mkdir /runs && chown safeform:safeform /runs

COPY --from=wheel /wheels /wheels
RUN pip install /wheels/*.whl && rm -rf /wheels

USER safeform
# Checked as the user that runs, away from any source tree: the installed packages import
# and the shipped scenarios are found by name.
WORKDIR /tmp
RUN python -c "import zenoh, osqp, mcap, agent.__main__, sim.__main__, coordinator.cli" \
 && python -c "from protocol.scenario import load_scenario; \
from protocol.scenario_catalog import DEFAULT_SCENARIO_NAME, find_scenario; \
load_scenario(find_scenario(DEFAULT_SCENARIO_NAME))" \
 && safeform scenarios >/dev/null
WORKDIR /runs
CMD ["safeform", "--help"]
