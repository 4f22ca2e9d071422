# The demo server: SQLite, simulated robot, the published data set loaded on first start.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends make && rm -rf /var/lib/apt/lists/*
RUN useradd --create-home --uid 10001 lab
WORKDIR /srv/app
COPY --chown=lab:lab . .
USER lab
# torch first, pinned to the CPU build, then the rest under the same pin (see Makefile).
RUN python -m venv .venv \
 && .venv/bin/pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu torch==2.13.0 \
 && .venv/bin/pip install --no-cache-dir -c constraints.txt -e . \
 && touch .venv/.run
ENV APP_HOST=0.0.0.0
EXPOSE 8000
CMD ["make", "run"]
