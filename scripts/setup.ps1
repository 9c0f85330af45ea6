# Sets up a Windows game host for `deepracing agent`: what scripts/setup.sh does for a developer
# box, for the machine that runs the F1 game. Creates .venv (Python 3.11+), installs the project
# with the [agent] extra only (no torch: the model runs on the GPU box), which on Windows brings
# pyvjoy, vgamepad and dxcam, then checks the pad drivers and that `deepracing agent` starts.
#
#   powershell -ExecutionPolicy Bypass -File scripts\setup.ps1            # from the checkout
#   $env:PYTHON = "C:\Python312\python.exe"; .\scripts\setup.ps1         # a given interpreter
#   .\scripts\setup.ps1 -Dev        # also the test tools (pytest, ruff, ...)
#   .\scripts\setup.ps1 -Firewall   # (administrator) let the game's UDP telemetry in from another PC
#
# Installing vgamepad runs the ViGEmBus driver installer when that driver is missing (accept it;
# set VGAMEPAD_SKIP_VIGEMBUS_INSTALL=true to skip). vJoy is a separate download. docs/game-host.md
# walks through all of it.
param(
    [switch]$Dev,
    [switch]$Firewall,
    [string]$Venv = ".venv"
)
$ErrorActionPreference = "Stop"
Set-Location (Join-Path $PSScriptRoot "..")

function Say([string]$msg) { Write-Host "setup: $msg" }

function Find-Python {
    # an explicit interpreter, else the py launcher's newest 3.x, else python on PATH; the
    # Microsoft Store's python.exe alias opens the Store instead of running, so each is tried
    $candidates = @()
    if ($env:PYTHON) { $candidates += , @($env:PYTHON) }
    if (Get-Command py -ErrorAction SilentlyContinue) { $candidates += , @("py", "-3") }
    if (Get-Command python -ErrorAction SilentlyContinue) { $candidates += , @("python") }
    foreach ($c in $candidates) {
        $exe = $c[0]
        $args0 = @($c | Select-Object -Skip 1)
        try {
            $path = & $exe @args0 -c "import sys; print(sys.executable if sys.version_info >= (3, 11) else '')" 2>$null
        } catch { continue }
        if ($LASTEXITCODE -eq 0 -and $path) { return $path.Trim() }
    }
    throw "setup: no Python 3.11+ found: install it from python.org (tick 'Add python.exe to PATH') or set `$env:PYTHON"
}

$VenvPy = Join-Path $Venv "Scripts\python.exe"
if (-not (Test-Path $VenvPy)) {
    $py = Find-Python
    Say "creating $Venv with $py"
    & $py -m venv $Venv
    if ($LASTEXITCODE -ne 0) { throw "setup: python -m venv failed" }
}
# Python before 3.13 reads time.monotonic() from GetTickCount64 on Windows (15.6 ms steps, CPython
# gh-88494); the agent stamps with protocol.clock_now.now_ns() (perf_counter_ns there), so 3.11+ is fine
$pip = @("-m", "pip", "--disable-pip-version-check")
& $VenvPy @pip install -q --upgrade pip
if ($LASTEXITCODE -ne 0) { throw "setup: pip upgrade failed" }
$extras = if ($Dev) { "agent,dev" } else { "agent" }
Say "installing deepracing[$extras] (no torch)"
& $VenvPy @pip install -e ".[$extras]"
if ($LASTEXITCODE -ne 0) { throw "setup: pip install -e .[$extras] failed" }

# --- checks: each prints what to do; none of them stops the setup ---
& $VenvPy -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('torch') is not None)"
if ($LASTEXITCODE -ne 0) { Say "note: torch is installed in $Venv; the agent never imports it" }

$vigem = Get-Service -Name ViGEmBus -ErrorAction SilentlyContinue
if ($vigem) {
    Say "ViGEmBus driver: installed ($($vigem.Status)) -> --joystick vigem"
} else {
    Say "ViGEmBus driver: not found; for --joystick vigem install ViGEmBus 1.17.333 (https://github.com/nefarius/ViGEmBus/releases) or reinstall vgamepad"
}
$vjoy = Get-PnpDevice -FriendlyName "*vJoy*" -ErrorAction SilentlyContinue
if ($vjoy) {
    Say "vJoy device: found -> --joystick vjoy:1 (enable axes X, Y, Z in 'Configure vJoy')"
} else {
    Say "vJoy device: not found; for --joystick vjoy install vJoy 2.1.9 (https://github.com/jshafer817/vJoy/releases) and enable device 1 with axes X, Y, Z"
}

if ($Firewall) {
    $rule = "DeepRacing game telemetry (UDP 20777)"
    if (-not (Get-NetFirewallRule -DisplayName $rule -ErrorAction SilentlyContinue)) {
        New-NetFirewallRule -DisplayName $rule -Direction Inbound -Protocol UDP -LocalPort 20777 -Action Allow -Profile Private | Out-Null
    }
    Say "firewall: inbound UDP 20777 allowed on private networks"
}

$deepracing = Join-Path $Venv "Scripts\deepracing.exe"
& $deepracing agent --help | Out-Null
if ($LASTEXITCODE -ne 0) { throw "setup: '$deepracing agent --help' failed" }
Say "ready: $deepracing agent --help works; next steps in docs/game-host.md"
