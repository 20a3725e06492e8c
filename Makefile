# The README's two commands are `make demo` and `make test`; every target makes its own venv.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
FLASK := $(BIN)/flask --app wsgi
export AVREG_INSTANCE_PATH ?= $(CURDIR)/instance
# The demo site's time zone when it is first loaded: its cameras see day or night by it.
DEMO_TIMEZONE ?= UTC

.PHONY: demo test venv venv-dev chromium nginx mono serve migrate simulate bench fuzz lint clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

venv: $(BIN)/python
	$(BIN)/pip install -q -r requirements.txt

venv-dev: $(BIN)/python
	$(BIN)/pip install -q -r requirements-dev.txt

$(AVREG_INSTANCE_PATH)/secret_key:
	mkdir -p $(AVREG_INSTANCE_PATH)
	umask 077 && $(BIN)/python -c "import secrets; print(secrets.token_hex(32))" > $@

$(AVREG_INSTANCE_PATH)/admin_password:
	mkdir -p $(AVREG_INSTANCE_PATH)
	umask 077 && $(BIN)/python -c "import secrets; print(secrets.token_urlsafe(12))" > $@

migrate: venv $(AVREG_INSTANCE_PATH)/secret_key
	$(FLASK) db upgrade

## Install, migrate, load the demo substation, then serve it live on $AVREG_BIND (:8000):
## gunicorn, one job worker (state inference and the alarm clock) and the demo feed (a fresh
## photo per camera every 30 s); Ctrl-C stops them all. The sign-in line and the admin API
## token (kept in instance/admin_token, 0600) are printed last, once the server answers;
## they log warnings only (AVREG_LOG_LEVEL=INFO make demo shows every request and job).
demo: migrate $(AVREG_INSTANCE_PATH)/admin_password
	$(FLASK) demo --timezone $(DEMO_TIMEZONE)
	@$(FLASK) users create --username admin --role admin --update-existing \
	  --password "$$(cat $(AVREG_INSTANCE_PATH)/admin_password)" >/dev/null
	@url=http://$${AVREG_BIND:-127.0.0.1:8000}; \
	token=$$($(FLASK) demo token --role admin --file $(AVREG_INSTANCE_PATH)/admin_token | tail -n 1); \
	[ -n "$$token" ] || exit 1; \
	export AVREG_LOG_LEVEL=$${AVREG_LOG_LEVEL:-WARNING}; \
	$(FLASK) worker & worker=$$!; \
	$(BIN)/gunicorn -c gunicorn.conf.py wsgi:app & server=$$!; \
	$(FLASK) demo feed --url $$url & feed=$$!; \
	trap 'kill $$feed $$worker $$server 2>/dev/null; wait' EXIT INT TERM; \
	$(FLASK) demo wait --url $$url --pid $$server --timeout 120 && sleep 2 && \
	echo "--- serving on $$url  (API: /api/v1, spec: /api/v1/openapi.json; Ctrl-C stops)" && \
	echo "--- sign in at $$url/admin/ as admin, password" \
	  "$$(cat $(AVREG_INSTANCE_PATH)/admin_password)  (kept in instance/admin_password)" && \
	echo "--- an admin API token (kept in instance/admin_token):" && \
	echo "$$token"; \
	wait $$server

## Beside a running `make demo` (another terminal): drive the demo's SCADA feed with switching
## and injected discrepancies. Options pass through: make simulate ARGS="--period 2 --hold 10"
simulate: migrate
	$(FLASK) scada simulate $(ARGS)

## Serve what `make demo` set up, without reloading the demo (AVREG_BIND picks the address):
## gunicorn and one job worker, which also runs the alarm clock (DESIGN §12).
serve: migrate
	$(FLASK) worker & worker=$$!; \
	trap 'kill $$worker 2>/dev/null' EXIT INT TERM; \
	$(BIN)/gunicorn -c gunicorn.conf.py wsgi:app

## Install what the tests need and run the whole suite: on every core (pytest-xdist), then the
## tests marked `serial` (they assert wall-clock bounds) alone. Both parts always run. The
## parallel part steals work (--dist worksteal) and starts the longest modules first
## (tests/conftest.py, LONG_MODULES_FIRST), so that no worker is left alone with a long test.
TEST_JOBS ?= $(shell n=$$(nproc 2>/dev/null || echo 2); [ $$n -gt 4 ] && n=4; echo $$n)
test: venv-dev chromium nginx mono
	@$(BIN)/python -m pytest -q -n $(TEST_JOBS) --dist worksteal -m "not serial"; parallel=$$?; \
	$(BIN)/python -m pytest -q -m serial; serial=$$?; \
	echo "parallel part: exit $$parallel; serial part: exit $$serial"; \
	test $$parallel -eq 0 && test $$serial -eq 0

# The browser tests drive Debian's Chromium (tests/ui); Playwright downloads no browser.
chromium:
	@command -v chromium >/dev/null || { \
	  SUDO=$$(command -v sudo >/dev/null && [ "$$(id -u)" != 0 ] && echo sudo); \
	  $$SUDO apt-get install -y -q chromium || { $$SUDO apt-get update -q && $$SUDO apt-get install -y -q chromium; }; }

# The scale-out test (tests/test_scale_out.py) puts Debian's nginx in front of two gunicorns.
nginx:
	@command -v nginx >/dev/null || [ -x /usr/sbin/nginx ] || { \
	  SUDO=$$(command -v sudo >/dev/null && [ "$$(id -u)" != 0 ] && echo sudo); \
	  $$SUDO apt-get install -y -q nginx-light || { $$SUDO apt-get update -q && $$SUDO apt-get install -y -q nginx-light; }; }

# The Unity package's C# core and tests compile with Mono's mcs and run under mono
# (tests/clients/test_unity_package.py); mono-mcs brings the runtime and System.dll.
mono:
	@command -v mcs >/dev/null && command -v mono >/dev/null || { \
	  SUDO=$$(command -v sudo >/dev/null && [ "$$(id -u)" != 0 ] && echo sudo); \
	  $$SUDO apt-get install -y -q mono-mcs || { $$SUDO apt-get update -q && $$SUDO apt-get install -y -q mono-mcs; }; }

bench: venv-dev mono nginx
	command -v wrk >/dev/null || (apt-get install -y -q wrk || sudo apt-get install -y -q wrk)
	$(BIN)/python bench/registration.py
	$(BIN)/python bench/api_registration.py
	$(BIN)/python bench/photos.py
	$(BIN)/python bench/photos.py nginx
	$(BIN)/python bench/registration_poll.py
	$(BIN)/python bench/inference.py
	$(BIN)/python bench/alarms.py
	$(BIN)/python bench/alarms.py iec104
	$(BIN)/python bench/tunnel.py
	$(BIN)/python bench/hardening.py
	$(BIN)/python bench/jobs.py
	$(BIN)/python bench/unity_client.py
	LOCALIZE_BENCH_FRAMES=$${LOCALIZE_BENCH_FRAMES:-300} $(BIN)/python bench/localize.py

## schemathesis over the whole spec, every role, on a populated database (FUZZ_SECONDS=600).
fuzz: venv-dev
	$(BIN)/python bench/fuzz.py

lint: venv-dev
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) .pytest_cache
