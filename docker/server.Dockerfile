# The crowdsourcing server (also runs the migrations and the simulated crowd). No torch here.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /app
COPY pyproject.toml README.md alembic.ini ./
COPY contract contract
COPY huge huge
COPY envs envs
COPY server server
COPY trainer trainer
COPY webui webui
COPY migrations migrations
RUN pip install -e . && useradd --create-home huge
USER huge
EXPOSE 8000
CMD ["huge", "serve", "--host", "0.0.0.0", "--port", "8000"]
