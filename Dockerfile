# consensus-slam: the package and its `cslam` entry point. One image for every process
# of a run (world, agents, recorder, dashboard); docker-compose.yml starts them.
FROM python:3.12-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /opt/consensus-slam
COPY pyproject.toml README.md ./
COPY protocol/ protocol/
COPY world/ world/
COPY agents/ agents/
COPY cslam/ cslam/
RUN pip install . && useradd --create-home --uid 1000 cslam && mkdir /data \
    && chown cslam /data

USER cslam
WORKDIR /data
ENTRYPOINT ["cslam"]
CMD ["--help"]
