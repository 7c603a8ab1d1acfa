# One image for every T2H role; the container's command picks the role (`t2h router`,
# `t2h haptics`, `t2h console`, ...). Plain Dockerfile syntax (no BuildKit-only features), so that
# Docker, podman and buildah build it alike. Build context: the repository root (see .dockerignore).
#
#   docker build -f deploy/Dockerfile -t t2h:latest .
#
# Build arguments:
#   BASE           a Debian-based image with Python >= 3.11 and its venv module. Default: the official
#                  Python slim image. Without a registry, deploy/base-image.sh makes one from Debian's
#                  own packages (`make base-image`; `make compose-up` does it when it must).
#   EXTRAS         T2H extras installed besides the core: "console" (the operator's page) and
#                  "franky" (the commander on a real Panda / FR3) by default, so every role runs
#                  from this one image; never the test, plotting or simulated-robot extras.
#   PIP_INDEX_URL  a package index of the lab's own (pip reads the build argument from the environment).
# pip trusts the CA certificates in deploy/build-ca/ if there are any (a TLS-intercepting proxy;
# deploy/build-ca/README.md): used in the build stage only, never copied into the image.
ARG BASE=docker.io/library/python:3.12-slim

FROM ${BASE} AS python
RUN python3 -c 'import sys, venv; assert sys.version_info >= (3, 11), sys.version' \
    || { echo "deploy/Dockerfile: BASE must have Python >= 3.11 with its venv module" >&2; exit 1; }

# ---- the dependencies, from pyproject.toml alone --------------------------------------------------
# A layer of its own keyed on the requirement list (not on pyproject.toml, which changes for entry
# points and packages): a change of T2H's code or metadata does not download them again.
FROM python AS requirements
# the stages that stay behind as the engine's layer cache say so (`podman image prune --filter
# label=t2h.build-cache` frees them)
LABEL t2h.build-cache=true
ARG EXTRAS=console,franky
COPY pyproject.toml /tmp/t2h/pyproject.toml
RUN python3 -c 'import sys, tomllib; p = tomllib.load(open(sys.argv[1], "rb"))["project"]; \
extras = [e for e in sys.argv[2].split(",") if e]; \
unknown = [e for e in extras if e not in p["optional-dependencies"]]; \
assert not unknown, f"unknown extras {unknown}"; \
print("\n".join(p["dependencies"] + [d for e in extras for d in p["optional-dependencies"][e]]))' \
    /tmp/t2h/pyproject.toml "$EXTRAS" > /tmp/requirements.txt

# The dependencies in a virtual environment of their own: the image's big layer, rebuilt only when
# the requirement list changes. T2H itself goes beside it (/opt/t2h-app, found through a .pth
# file), so that a change of T2H's code makes a layer of a few MB, not a copy of the whole venv.
FROM python AS deps
LABEL t2h.build-cache=true
ARG PIP_INDEX_URL
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PIP_PROGRESS_BAR=off
COPY deploy/build-ca/ /tmp/build-ca/
COPY --from=requirements /tmp/requirements.txt /tmp/requirements.txt
# setuptools is installed here so that T2H itself builds without fetching anything (no build isolation)
RUN set -eu; \
    cat /tmp/build-ca/*.pem /tmp/build-ca/*.crt > /tmp/build-ca.bundle 2>/dev/null || true; \
    if [ -s /tmp/build-ca.bundle ]; then export PIP_CERT=/tmp/build-ca.bundle; fi; \
    python3 -m venv /opt/t2h; \
    /opt/t2h/bin/pip install -q -r /tmp/requirements.txt 'setuptools>=77'; \
    echo /opt/t2h-app > "$(/opt/t2h/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/t2h-app.pth"

# what runs: the same environment without pip and setuptools
FROM deps AS venv
RUN /opt/t2h/bin/pip uninstall -q -y setuptools pip

FROM deps AS build
COPY pyproject.toml README.md LICENSE /tmp/t2h/
COPY t2h /tmp/t2h/t2h
COPY schemas /tmp/t2h/schemas
COPY services /tmp/t2h/services
COPY bench /tmp/t2h/bench
RUN /opt/t2h/bin/pip install -q --no-deps --no-build-isolation --target /opt/t2h-app /tmp/t2h \
    && /opt/t2h/bin/python -c 'import t2h.services.cli'

# ---- the runtime image ---------------------------------------------------------------------------
FROM python
# A user of its own (never root), uid and gid 10001: the secrets compose mounts (passwords, private
# keys, mode 0640) belong to group 10001 on the host (deploy/compose.sh sees to it). /var/lib/t2h/state
# is where services keep state across restarts ($XDG_STATE_HOME/t2h: the haptics calibration);
# compose mounts a volume there, which starts with this folder's owner.
RUN groupadd --system --gid 10001 t2h \
    && useradd --system --uid 10001 --gid 10001 --home-dir /var/lib/t2h --shell /usr/sbin/nologin t2h \
    && mkdir -p /var/lib/t2h/state \
    && chown -R t2h:t2h /var/lib/t2h
COPY --from=venv /opt/t2h /opt/t2h
COPY deploy/t2h.toml /etc/t2h/t2h.toml
COPY deploy/healthcheck.sh /usr/local/bin/t2h-healthcheck
RUN chmod 0755 /usr/local/bin/t2h-healthcheck
ENV PATH=/opt/t2h-app/bin:/opt/t2h/bin:$PATH \
    T2H_CONFIG=/etc/t2h/t2h.toml \
    XDG_STATE_HOME=/var/lib/t2h/state \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1
# last: the one layer a change of T2H's code rebuilds
COPY --from=build /opt/t2h-app /opt/t2h-app
USER t2h
WORKDIR /var/lib/t2h
ENTRYPOINT ["t2h"]
CMD ["--help"]
