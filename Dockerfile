# The image every operator service of compose.yaml runs (CPU only). Operators that need torch
# add it here when they land.
FROM python:3.11-slim
WORKDIR /app
COPY . /app
RUN pip install --no-cache-dir -e .
