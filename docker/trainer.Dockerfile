# The HuGE trainer: the server image's code plus torch (CPU build) and the plotting packages.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
# PyPI's default torch wheel for Linux is the multi-GB CUDA build. Point TORCH_INDEX_URL at a CPU
# wheel index to get the small one (or leave it empty on a machine with an NVIDIA GPU).
ARG TORCH_INDEX_URL=""
RUN pip install ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} "torch==2.13.0"
WORKDIR /app
COPY pyproject.toml README.md alembic.ini ./
COPY contract contract
COPY huge huge
COPY envs envs
COPY server server
COPY trainer trainer
COPY webui webui
COPY migrations migrations
RUN pip install -e ".[trainer,distributed]" && useradd --create-home huge && mkdir /runs && chown huge /runs
USER huge
CMD ["huge", "train", "--help"]
