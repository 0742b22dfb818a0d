# Source this (`. scripts/env.sh`) to run plain cargo commands outside make: it sets up
# (once) and activates the cached Python environment whose PyTorch provides libtorch.
venv="$("$(dirname "${BASH_SOURCE[0]}")/setup.sh")" || return 1
export VIRTUAL_ENV="$venv" PATH="$venv/bin:$PATH" LIBTORCH_USE_PYTORCH=1 REACT_PYTHON="$venv/bin/python"
