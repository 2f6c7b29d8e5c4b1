# Quick start: `make demo` then `make test`. The first run creates .venv and installs everything.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
APT_PKGS := libusb-1.0-0 libgl1 libgomp1

.PHONY: demo test bench sysdeps venv clean

$(STAMP): pyproject.toml constraints.txt
	@$(MAKE) --no-print-directory sysdeps
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch/torchvision from this machine's disk (pip, not uv/poetry: see README)
	$(BIN)/pip install -q torch==2.14.1 torchvision==0.29.1
	# constraints.txt: the versions the last green CI ran (a new release of a dependency must not
	# change a seeded run or break the build unseen); refresh it on purpose, see README
	$(BIN)/pip install -q -c constraints.txt -e '.[all]'
	touch $(STAMP)

venv: $(STAMP)

# open3d needs these shared libraries; install them where they are missing.
sysdeps:
	@missing=""; for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

demo: $(STAMP)
	$(BIN)/cell demo

test: $(STAMP)
	$(BIN)/python -m pytest tests

bench: $(STAMP)
	for b in bench/*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info
