# Two commands on a fresh machine: `make run` and `make test`.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install run test chromium postgres clean

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

# Prints the login URL (http://127.0.0.1:8000/?token=…) with a fresh operator token, unless
# ASSENT_OPERATOR_TOKEN is set (then sign in with that token at http://127.0.0.1:8000/).
run: install
	$(VENV)/bin/assent serve --host 127.0.0.1 --port 8000 --data-dir ./data

# Browser tests need Debian's chromium; install it when missing (root, apt).
chromium:
	@command -v chromium >/dev/null 2>&1 || (apt-get update -qq && apt-get install -y -qq chromium >/dev/null)

# The PostgreSQL store test starts its own throwaway server from Debian's postgresql
# (initdb is not on PATH: look under /usr/lib/postgresql/*/bin/).
postgres:
	@ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 || (apt-get update -qq && apt-get install -y -qq postgresql >/dev/null)

test: install chromium postgres
	$(PY) -m pytest -q
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info
