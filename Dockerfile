# Headless Wheelie server: MuJoCo with EGL, installed the README way (`make setup`).
# Build: docker build -t wheelie .
# Run:   docker run --rm -p 8080:8080 -p 8000:8000 -e WHEELIE_TOKEN=change-me wheelie
FROM python:3.11-slim-bookworm

# EGL/GL libraries for MuJoCo's offscreen rendering; make for the README's commands.
RUN apt-get update \
 && apt-get install -y --no-install-recommends make libegl1 libgl1 libgles2 libglvnd0 \
 && rm -rf /var/lib/apt/lists/*

ENV MUJOCO_GL=egl PYTHONUNBUFFERED=1
WORKDIR /app
COPY . /app
RUN make setup

EXPOSE 8080 8000
# A non-loopback bind requires a token, and with it every API call (reads too) and the UI (it
# asks for the token) need it. Bound to 0.0.0.0 any Host is served; a browser's mutating
# request must come from the page's own origin (add others with --allow-origin ORIGIN).
CMD ["sh", "-c", ".venv/bin/wheelie serve --host 0.0.0.0 --ui-port 8080 --api-port 8000 --token \"${WHEELIE_TOKEN:?set WHEELIE_TOKEN}\""]
