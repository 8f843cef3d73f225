"""Opens the Rerun web viewer that `asor up/demo --rerun web` serves in headless
Chromium, waits real seconds (the viewer is wasm), and reports what the page
read from the log feed and a screenshot.

Usage: python3 live_view.py VIEWER_URL GRPC_PORT OUT.png WAIT_S [MIN_BYTES]

Prints one JSON line: the bytes the page received from the gRPC feed (the
recording itself, not the viewer's own files), the feed requests it made, and
the screenshot's path. Exits 1 when the page read less than MIN_BYTES from the
feed (default 100 000): the server answering is not enough, the recording must
have reached the page. Needs Debian's `chromium` and `websocket-client`.
"""
import base64, json, socket, subprocess, sys, tempfile, time, urllib.request
import websocket

url, grpc_port, out, wait = sys.argv[1], int(sys.argv[2]), sys.argv[3], float(sys.argv[4])
min_bytes = int(sys.argv[5]) if len(sys.argv) > 5 else 100_000

s = socket.socket(); s.bind(("127.0.0.1", 0)); debug_port = s.getsockname()[1]; s.close()
profile = tempfile.mkdtemp()
chrome = subprocess.Popen(
    ["chromium", "--headless=new", "--no-sandbox", "--use-angle=swiftshader",
     "--enable-unsafe-swiftshader", "--window-size=1600,1000",
     "--remote-allow-origins=*", f"--remote-debugging-port={debug_port}",
     f"--user-data-dir={profile}", "about:blank"],
    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
try:
    tabs = None
    for _ in range(100):
        try:
            tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{debug_port}/json"))
            break
        except Exception:
            time.sleep(0.2)
    if tabs is None:
        sys.exit("chromium did not open its debugging port")
    page = [t for t in tabs if t["type"] == "page"][0]
    ws = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=60)
    next_id = 0
    feed = {}  # requestId -> url, for requests to the gRPC feed
    received = 0

    def handle(m):
        global received
        method, p = m.get("method"), m.get("params", {})
        if method == "Network.requestWillBeSent":
            u = p["request"]["url"]
            if f":{grpc_port}/" in u:
                feed[p["requestId"]] = u
        elif method == "Network.dataReceived" and p.get("requestId") in feed:
            received += p.get("dataLength", 0)

    def call(method, **params):
        global next_id
        next_id += 1
        ws.send(json.dumps({"id": next_id, "method": method, "params": params}))
        while True:
            m = json.loads(ws.recv())
            if m.get("id") == next_id:
                return m.get("result", {})
            handle(m)

    call("Network.enable")
    call("Page.enable")
    call("Page.navigate", url=url)
    end = time.time() + wait
    ws.settimeout(0.5)
    while time.time() < end:
        try:
            handle(json.loads(ws.recv()))
        except websocket.WebSocketTimeoutException:
            pass
    ws.settimeout(60)
    shot = call("Page.captureScreenshot", format="png")["data"]
    open(out, "wb").write(base64.b64decode(shot))
    print(json.dumps({"feed_bytes": received, "feed_requests": sorted(set(feed.values())),
                      "screenshot": out}))
    sys.exit(0 if received >= min_bytes else 1)
finally:
    chrome.terminate()
    chrome.wait()
