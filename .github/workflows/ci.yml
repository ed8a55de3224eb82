name: ci
on:
  push:
    branches: [main]
  pull_request:

jobs:
  test:
    # The same matrix as .ci/run: the whole suite once per supported LeRobot release, each in an
    # environment built like a user's (stock LeRobot first, then the plugin wheel; scripts/setup_env.sh).
    name: tests (LeRobot ${{ matrix.lerobot }})
    runs-on: ubuntu-latest
    timeout-minutes: 90
    strategy:
      fail-fast: false
      matrix:
        lerobot: ["0.6.1", "0.7.1"]
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.12"
      - name: Cache the LeRobot ${{ matrix.lerobot }} environment
        uses: actions/cache@v4
        with:
          path: .venvs/lerobot-${{ matrix.lerobot }}
          key: venv-${{ runner.os }}-lerobot-${{ matrix.lerobot }}-${{ hashFiles('pyproject.toml', 'scripts/setup_env.sh', 'scripts/check_freeze.py', 'scripts/lerobot_versions.sh') }}
      - name: Set up and run the tests (the README's test command)
        env:
          MUJOCO_GL: egl
          # CPU-only runner: take torch's CPU wheels (about 0.2 GB instead of the 3+ GB CUDA stack), as a CPU
          # user would; the stock-then-plugin install and its freeze check are the same either way.
          PIP_EXTRA_INDEX_URL: https://download.pytorch.org/whl/cpu
        run: |
          sudo apt-get update && sudo apt-get install -y libegl1 libgl1 libgl1-mesa-dri libegl-mesa0
          ./.ci/run --lerobot=${{ matrix.lerobot }}
