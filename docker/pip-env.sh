# Sourced by the Dockerfile's build stage before pip runs: pip's package index and trust
# store from the build arguments (docs/containers.md, "Behind a proxy").
#   PIP_INDEX_URL / PIP_EXTRA_INDEX_URL   empty = unset (pip's default, PyPI)
#   EXTRA_CA_CERT, docker/ca/*.crt|*.pem  appended to the system CA bundle -> PIP_CERT
[ -n "${PIP_INDEX_URL:-}" ] || unset PIP_INDEX_URL
[ -n "${PIP_EXTRA_INDEX_URL:-}" ] || unset PIP_EXTRA_INDEX_URL
export PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_DEFAULT_TIMEOUT=120
_hil_extra=$(find /tmp/ca -maxdepth 1 -type f \( -name '*.crt' -o -name '*.pem' \) | sort)
if [ -n "${EXTRA_CA_CERT:-}" ] || [ -n "$_hil_extra" ]; then
    {
        [ ! -f /etc/ssl/certs/ca-certificates.crt ] || cat /etc/ssl/certs/ca-certificates.crt
        for _hil_f in $_hil_extra; do cat "$_hil_f"; echo; done
        [ -z "${EXTRA_CA_CERT:-}" ] || printf '%s\n' "$EXTRA_CA_CERT"
    } > /tmp/pip-ca.pem
    export PIP_CERT=/tmp/pip-ca.pem
    echo "pip-env: pip trusts the system CAs plus $(echo $_hil_extra | wc -w) file(s) from docker/ca/${EXTRA_CA_CERT:+ and EXTRA_CA_CERT}"
fi
unset EXTRA_CA_CERT _hil_extra _hil_f
