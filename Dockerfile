# Assent console: `docker build -t assent . && docker run -p 127.0.0.1:8000:8000 -v assent-data:/data assent`
# Authentication is always on: the log prints a login URL with a fresh operator token, or pass
# `-e ASSENT_OPERATOR_TOKEN=…` (and `-e ASSENT_REVIEWER_TOKEN=…`). Reached by another name than
# localhost? add it: `-e ASSENT_ALLOWED_HOSTS=console.example`. No TLS: put a reverse proxy in front
# for anything but loopback (docs/security.md).
FROM python:3.11-slim

# Mesa/EGL for pybullet's EGL renderer plugin (falls back to its tiny renderer without a GPU),
# libgomp for torch; nothing is downloaded at run time.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libgl1 libgles2 libglx-mesa0 libegl-mesa0 \
      libgl1-mesa-dri libglib2.0-0 libgomp1 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md ./
COPY core ./core
COPY server ./server
# torch 2.13.0 (pinned) as the CPU wheel; the rest from PyPI
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu \
 && pip install --no-cache-dir -e .
COPY web ./web
COPY models ./models
COPY scenes ./scenes

ENV PYTHONUNBUFFERED=1
EXPOSE 8000
VOLUME ["/data"]
# inside the container the console must listen on all interfaces to be reachable through -p —
# safe only because every request is authenticated and Host/Origin-checked (server/auth.py; there
# is no switch to turn that off); viser itself stays bound to 127.0.0.1 and is reached only through
# the console's authenticated proxy
CMD ["assent", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
