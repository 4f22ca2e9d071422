# The demo server: SQLite, simulated robot, the published data set loaded on first start.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends make \
 && rm -rf /var/lib/apt/lists/*
RUN useradd --create-home --uid 10001 lab
WORKDIR /srv/app
COPY --chown=lab:lab . .
USER lab
# As the Makefile does: torch first (the CPU build), everything else under the same pin,
# mediapipe without its opencv-contrib dependency, then the offline pose model.
RUN python -m venv .venv \
 && .venv/bin/pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu torch==2.13.0 \
 && .venv/bin/pip install --no-cache-dir -c constraints.txt -e . \
 && .venv/bin/pip install --no-cache-dir -c constraints.txt --no-deps mediapipe==1.2.3 \
 && .venv/bin/python scripts/build_pose_model.py --model full --model lite --model heavy \
 && touch .venv/.run
ENV APP_HOST=0.0.0.0
EXPOSE 8000
CMD ["make", "run"]
