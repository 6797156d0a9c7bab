"""The flags every headless Chromium run of the viewer uses (tests and the README screenshot).

Without the background-networking flags Chromium tries hosts this machine cannot
reach; the page's fetches run under virtual time, so a snapshot waits for them
(the caller adds ``--virtual-time-budget``)."""

FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
    "--force-device-scale-factor=1",
)
