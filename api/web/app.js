/* mri3d measuring page (issue 13). Plain ES2020, no build step; the only library is the vendored Leaflet.
 *
 * Pixels follow the API: (u, v) = (column, row) with the centre of the top-left pixel at (0, 0).
 * An image drawn at scale s with its top-left corner at canvas point (ox, oy) puts pixel (u, v)'s centre at
 * (ox + (u + 0.5) s, oy + (v + 0.5) s) in CSS pixels of the canvas; each canvas publishes its view in
 * data-view (scale, offset_x, offset_y, image_width, image_height) for tests and tools.
 *
 * Hooks kept for automated tests: [data-role=map], [data-role=left-image], [data-role=right-image],
 * [data-role=measurement] (data-json: the API's answer, data-request: the body sent, data-kind),
 * [data-role=relocalization], [data-role=refusal], input[type=file][data-role=relocalize-photo].
 */
"use strict";

(function () {
  const $ = (sel, root = document) => root.querySelector(sel);
  const el = (tag, attrs = {}, ...children) => {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs)) {
      if (k === "class") node.className = v;
      else if (k === "text") node.textContent = v;
      else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
      else node.setAttribute(k, v);
    }
    for (const c of children) node.append(c);
    return node;
  };
  const fmt = (x, d = 3) => (x === null || x === undefined || Number.isNaN(x) ? "–" : Number(x).toFixed(d));
  const setStatus = (text) => { $("[data-role=status]").textContent = text; };

  // ---- HTTP ------------------------------------------------------------------------------------------------

  // An API token (servers run with --require-token-for-reads) is kept for this tab only (sessionStorage) and
  // sent as "Authorization: Bearer ..." with every request; a 401 asks for one.
  const TOKEN_KEY = "mri3d.token";
  const token = () => { try { return sessionStorage.getItem(TOKEN_KEY) || ""; } catch (e) { return ""; } };
  const withToken = (headers = {}) => (token() ? { ...headers, Authorization: `Bearer ${token()}` } : headers);

  function askForToken(problem) {
    const form = $("[data-role=token-form]");
    $("[data-role=token-reason]").textContent = token()
      ? "The API token was refused; another one" : "This server needs an API token";
    form.dataset.detail = (problem && problem.detail) || "";
    form.hidden = false;
  }
  $("[data-role=token-form]").addEventListener("submit", (ev) => {
    ev.preventDefault();
    sessionStorage.setItem(TOKEN_KEY, $("[data-role=token-input]").value.trim());
    location.reload();
  });
  $("[data-role=token-forget]").hidden = !token();
  $("[data-role=token-forget]").addEventListener("click", () => { sessionStorage.removeItem(TOKEN_KEY); location.reload(); });

  async function call(path, options = {}) {
    const response = await fetch(path, { credentials: "same-origin", ...options, headers: withToken(options.headers) });
    const type = response.headers.get("content-type") || "";
    const body = type.includes("json") ? await response.json() : await response.text();
    if (response.status === 401) askForToken(body);
    return { ok: response.ok, status: response.status, body };
  }

  /** An image's URL for an <img>: the file itself, or (with a token, which an <img> cannot send) a blob of it. */
  async function imageSource(url) {
    if (!token()) return { src: url, release: () => {} };
    const response = await fetch(url, { credentials: "same-origin", headers: withToken() });
    if (response.status === 401) askForToken(await response.json().catch(() => null));
    if (!response.ok) throw new Error(`the image could not be loaded (${response.status})`);
    const src = URL.createObjectURL(await response.blob());
    return { src, release: () => URL.revokeObjectURL(src) };
  }
  const getJSON = (path) => call(path);
  const postJSON = (path, body) => call(path, {
    method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
  const samePath = (url) => { const u = new URL(url, location.href); return u.pathname + u.search; };
  const problemText = (p) => (p && typeof p === "object" ? `${p.title || "Error"} (${p.status}): ${p.detail || ""}`
    : String(p));

  // ---- small linear algebra --------------------------------------------------------------------------------

  const matmul = (A, B) => A.map((row) => B[0].map((_, j) => row.reduce((s, a, k) => s + a * B[k][j], 0)));
  const matvec = (A, x) => A.map((row) => row.reduce((s, a, k) => s + a * x[k], 0));
  const transpose = (A) => A[0].map((_, j) => A.map((row) => row[j]));
  function inv3(m) {
    const [[a, b, c], [d, e, f], [g, h, i]] = m;
    const A = e * i - f * h, B = -(d * i - f * g), C = d * h - e * g;
    const det = a * A + b * B + c * C;
    return [[A / det, -(b * i - c * h) / det, (b * f - c * e) / det],
      [B / det, (a * i - c * g) / det, -(a * f - c * d) / det],
      [C / det, -(a * h - b * g) / det, (a * e - b * d) / det]];
  }
  const skew = ([x, y, z]) => [[0, -z, y], [z, 0, -x], [-y, x, 0]];

  /** F with x_r' F x_l = 0: F = K_r^-T [t]x R K_l^-1, where x_r = R x_l + t (from T_left_from_right). */
  function fundamental(pair) {
    const T = pair.T_left_from_right;
    const Rlr = [T[0].slice(0, 3), T[1].slice(0, 3), T[2].slice(0, 3)];
    const tlr = [T[0][3], T[1][3], T[2][3]];
    const R = transpose(Rlr);
    const t = matvec(R, tlr).map((x) => -x);
    const E = matmul(skew(t), R);
    return matmul(matmul(transpose(inv3(pair.right.camera.K)), E), inv3(pair.left.camera.K));
  }

  // ---- lens distortion (OpenCV's model) and the epipolar curve of distorted cameras -------------------------

  /** OpenCV's coefficients k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4]]] padded with zeros to 12 (tilt is not modelled). */
  const distCoeffs = (dist) => { const k = (dist || []).slice(0, 12).map(Number); while (k.length < 12) k.push(0); return k; };
  const hasDistortion = (dist) => (dist || []).some((c) => Math.abs(c) > 0);

  /** Normalised undistorted (x, y) -> normalised distorted (xd, yd) and the Jacobian d(xd, yd)/d(x, y). */
  function distortNormalised(k, x, y) {
    const [k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4] = k;
    const r2 = x * x + y * y, r4 = r2 * r2, r6 = r4 * r2;
    const N = 1 + k1 * r2 + k2 * r4 + k3 * r6, D = 1 + k4 * r2 + k5 * r4 + k6 * r6;
    const a = N / D, da = ((k1 + 2 * k2 * r2 + 3 * k3 * r4) * D - N * (k4 + 2 * k5 * r2 + 3 * k6 * r4)) / (D * D); // d a / d r2
    const xd = x * a + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r4;
    const yd = y * a + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r4;
    const px = s1 + 2 * s2 * r2, py = s3 + 2 * s4 * r2;
    const J = [[a + 2 * x * x * da + 2 * p1 * y + 6 * p2 * x + 2 * x * px, 2 * x * y * da + 2 * p1 * x + 2 * p2 * y + 2 * y * px],
      [2 * x * y * da + 2 * p1 * x + 2 * p2 * y + 2 * x * py, a + 2 * y * y * da + 6 * p1 * y + 2 * p2 * x + 2 * y * py]];
    return { xd, yd, J };
  }

  /** Pixel of a point X = [X, Y, Z] in camera coordinates (Z > 0), as cv2.projectPoints with rvec = tvec = 0. */
  function projectPoint(K, dist, X) {
    const x = X[0] / X[2], y = X[1] / X[2];
    const { xd, yd } = distortNormalised(distCoeffs(dist), x, y);
    return [K[0][0] * xd + K[0][1] * yd + K[0][2], K[1][1] * yd + K[1][2]];
  }

  /** Normalised undistorted (x, y) of a raw (distorted) pixel: the inverse of projectPoint, as cv2.undistortPoints
   * (without R and P) but iterated to convergence: OpenCV's fixed-point start, then Newton steps on the distortion
   * until the reprojection is within 1e-9 px (cv2.undistortPoints stops after 5 fixed-point steps by default). */
  function undistortPoint(K, dist, px) {
    const fx = K[0][0], sk = K[0][1], cx = K[0][2], fy = K[1][1], cy = K[1][2];
    const yd0 = (px[1] - cy) / fy, xd0 = (px[0] - cx - sk * yd0) / fx;
    if (!hasDistortion(dist)) return [xd0, yd0];
    const k = distCoeffs(dist), tol = 1e-9 / Math.max(Math.abs(fx), Math.abs(fy));
    let x = xd0, y = yd0;
    const residual = (x, y) => { const d = distortNormalised(k, x, y); return { ...d, ex: xd0 - d.xd, ey: yd0 - d.yd }; };
    let r = residual(x, y);
    for (let i = 0; i < 50 && Math.hypot(r.ex, r.ey) > tol; i++) {
      const [[a, b], [c, d]] = r.J, det = a * d - b * c;
      let dx, dy;
      if (Math.abs(det) > 1e-12) { dx = (d * r.ex - b * r.ey) / det; dy = (a * r.ey - c * r.ex) / det; }
      else { dx = r.ex; dy = r.ey; } // a fold of the model: a fixed-point step
      let step = 1, next = residual(x + dx, y + dy);
      while (Math.hypot(next.ex, next.ey) > Math.hypot(r.ex, r.ey) && step > 1e-4) { // damped if it overshoots
        step /= 2; next = residual(x + step * dx, y + step * dy);
      }
      x += step * dx; y += step * dy; r = next;
    }
    return [x, y];
  }

  /** The largest normalised radius a pixel of the image can have (undistorted border pixels, with a 10 % margin):
   * points further out are not seen, whatever the polynomial model says where it folds back. */
  function viewRadius(K, dist, size) {
    const [W, H] = size;
    let rMax = 0;
    for (let i = 0; i <= 16; i++) {
      const u = -0.5 + (W * i) / 16, v = -0.5 + (H * i) / 16;
      for (const p of [[u, -0.5], [u, H - 0.5], [-0.5, v], [W - 0.5, v]]) rMax = Math.max(rMax, Math.hypot(...undistortPoint(K, dist, p)));
    }
    return 1.1 * rMax;
  }

  /** Clip the segment p-q to the image [-0.5, W - 0.5] x [-0.5, H - 0.5] (Liang-Barsky): [t0, t1] along it, or null. */
  function clipSegment(p, q, W, H, m = 0) {
    let t0 = 0, t1 = 1;
    const du = q[0] - p[0], dv = q[1] - p[1];
    for (const [P, Q] of [[-du, p[0] + 0.5 + m], [du, W - 0.5 + m - p[0]], [-dv, p[1] + 0.5 + m], [dv, H - 0.5 + m - p[1]]]) {
      if (P === 0) { if (Q < 0) return null; continue; }
      const t = Q / P;
      if (P < 0) { if (t > t1) return null; if (t > t0) t0 = t; } else { if (t < t0) return null; if (t < t1) t1 = t; }
    }
    return [t0, t1];
  }

  /** The epipolar curve in the right image of left pixel leftPx of a pair with lens distortion: the pixel is
   * undistorted into its ray, points along the ray at depths (left camera z) from `near` m to infinity (the
   * vanishing point) are projected with the right camera's K and distortion, the samples refined until each chord
   * is within `tol` px of the curve, and the polyline clipped to the image `size` = [W, H] (default the right
   * camera's size_px). Returns a list of polylines [[u, v], ...] (empty if the ray is not seen by the right camera).
   * opts: {near = 0.5, far = 1000 (a sample; beyond it only the vanishing point), tol = 0.05}. */
  function epipolarCurve(pair, leftPx, size, opts = {}) {
    const near = opts.near ?? 0.5, far = opts.far ?? 1000, tol = opts.tol ?? 0.05;
    const Kl = pair.left.camera.K, Kr = pair.right.camera.K, dr = pair.right.camera.dist;
    const [W, H] = size || pair.right.camera.size_px;
    const T = pair.T_left_from_right;
    const R = transpose([T[0].slice(0, 3), T[1].slice(0, 3), T[2].slice(0, 3)]); // x_r = R x_l + t
    const t = matvec(R, [T[0][3], T[1][3], T[2][3]]).map((x) => -x);
    const [x, y] = undistortPoint(Kl, pair.left.camera.dist, leftPx);
    const a = matvec(R, [x, y, 1]);
    const rMax = hasDistortion(dr) ? viewRadius(Kr, dr, [W, H]) : Infinity;
    // w = 1 / depth: X_r = depth (a + w t), and a pixel does not change with the positive factor depth
    const at = (w) => {
      const X = [a[0] + w * t[0], a[1] + w * t[1], a[2] + w * t[2]];
      if (!(X[2] > 1e-12) || Math.hypot(X[0] / X[2], X[1] / X[2]) > rMax) return null;
      return projectPoint(Kr, dr, X);
    };
    const ws = [0];
    for (let d = far; d > near; d /= 2) ws.push(1 / d);
    ws.push(1 / near);
    // refine between samples: a chord further than tol from the curve's midpoint, or a seen/unseen boundary
    const samples = [];
    const refine = (w0, p0, w1, p1, depth) => {
      const wm = (w0 + w1) / 2, pm = at(wm);
      let split = depth < 40 && w1 - w0 > 1e-15;
      if (split && p0 && p1 && pm) {
        const du = p1[0] - p0[0], dv = p1[1] - p0[1], L = Math.hypot(du, dv);
        const off = L > 0 ? Math.abs(du * (pm[1] - p0[1]) - dv * (pm[0] - p0[0])) / L : 0;
        // the curve may be seen if the chord, widened by the midpoint's offset, or the midpoint meets the image
        const seen = clipSegment(p0, p1, W, H, 2 * off + tol) || clipSegment(pm, pm, W, H, tol);
        split = (off > tol || (L > 8 && depth < 12)) && !!seen; // short chords; detail only where it may be seen
      } else if (split && !p0 && !p1 && !pm) split = false; // unseen (possibly a seen stretch between: rare)
      else if (split && (!p0 !== !p1) && depth >= 30) split = false; // the seen/unseen boundary found to ~1e-9
      if (split) { refine(w0, p0, wm, pm, depth + 1); samples.push([wm, pm]); refine(wm, pm, w1, p1, depth + 1); }
    };
    let prev = [ws[0], at(ws[0])];
    samples.push(prev);
    for (const w of ws.slice(1)) {
      const cur = [w, at(w)];
      refine(prev[0], prev[1], cur[0], cur[1], 0);
      samples.push(cur); prev = cur;
    }
    // the seen samples, clipped to the image, as polylines
    const lines = [];
    let line = [];
    const flush = () => { if (line.length >= 2) lines.push(line); line = []; };
    for (let i = 0; i + 1 < samples.length; i++) {
      const p = samples[i][1], q = samples[i + 1][1];
      if (!p || !q) { flush(); continue; }
      const c = clipSegment(p, q, W, H);
      if (!c) { flush(); continue; }
      const s = [p[0] + c[0] * (q[0] - p[0]), p[1] + c[0] * (q[1] - p[1])];
      const e = [p[0] + c[1] * (q[0] - p[0]), p[1] + c[1] * (q[1] - p[1])];
      if (!line.length) line.push(s);
      line.push(e);
      if (c[1] < 1) flush();
    }
    flush();
    return lines;
  }

  /** What the right image shows for left pixel leftPx: {type: "line", abc} (a u + b v + c = 0) for a rectified pair
   * (the same row) or one without distortion (F x), else {type: "curve", lines} (epipolarCurve's polylines). */
  function epipolar(pair, leftPx, size) {
    if (pair.left.camera.rectified && pair.right.camera.rectified) return { type: "line", abc: [0, 1, -leftPx[1]] };
    if (!hasDistortion(pair.left.camera.dist) && !hasDistortion(pair.right.camera.dist)) {
      return { type: "line", abc: matvec(fundamental(pair), [leftPx[0], leftPx[1], 1]) };
    }
    return { type: "curve", lines: epipolarCurve(pair, leftPx, size) };
  }

  // ---- local metres around a latitude/longitude (WGS 84) ---------------------------------------------------

  const A_WGS84 = 6378137.0, E2 = 6.69437999014e-3;
  function offset(lat, lon, east, north) {
    const phi = (lat * Math.PI) / 180, s = Math.sin(phi);
    const w = Math.sqrt(1 - E2 * s * s);
    const M = (A_WGS84 * (1 - E2)) / (w * w * w), N = A_WGS84 / w;
    return [lat + ((north / M) * 180) / Math.PI, lon + ((east / (N * Math.cos(phi))) * 180) / Math.PI];
  }
  /** The 1-sigma ellipse of a 2x2 east/north covariance (m^2) around lat/lon, as a lat/lon ring. */
  function ellipseRing(lat, lon, C, k = 1, n = 48) {
    const ee = C[0][0], en = C[0][1], nn = C[1][1];
    const tr = ee + nn, det = ee * nn - en * en;
    const disc = Math.sqrt(Math.max(tr * tr / 4 - det, 0));
    const l1 = Math.max(tr / 2 + disc, 0), l2 = Math.max(tr / 2 - disc, 0);
    const th = 0.5 * Math.atan2(2 * en, ee - nn);
    const ring = [];
    for (let i = 0; i < n; i++) {
      const t = (2 * Math.PI * i) / n;
      const a = k * Math.sqrt(l1) * Math.cos(t), b = k * Math.sqrt(l2) * Math.sin(t);
      ring.push(offset(lat, lon, a * Math.cos(th) - b * Math.sin(th), a * Math.sin(th) + b * Math.cos(th)));
    }
    return ring;
  }
  /** Horizontal viewing direction (unit east, north) of a camera: the optical axis, R_enu_from_cam's 3rd column. */
  function heading(R) {
    const e = R[0][2], n = R[1][2], h = Math.hypot(e, n) || 1;
    return [e / h, n / h];
  }
  const utmEpsg = (lat, lon) => `EPSG:${lat >= 0 ? 326 : 327}${String(Math.floor((lon + 180) / 6) + 1).padStart(2, "0")}`;

  // ---- the map ---------------------------------------------------------------------------------------------

  const mapEl = $("[data-role=map]");
  const map = L.map(mapEl, { zoomSnap: 0.25, maxZoom: 24, minZoom: 2, preferCanvas: false }).setView([20, 0], 2);
  L.control.scale({ imperial: false }).addTo(map);
  const basemapUrl = document.body.dataset.basemap || "";
  if (basemapUrl) {
    L.tileLayer(basemapUrl, { maxZoom: 24, maxNativeZoom: 19,
      attribution: document.body.dataset.basemapAttribution || "" }).addTo(map);
  }
  const layers = {
    tracks: L.layerGroup().addTo(map),
    ellipses: L.layerGroup().addTo(map),
    cameras: L.layerGroup().addTo(map),
    measured: L.layerGroup().addTo(map),
    relocalised: L.layerGroup().addTo(map),
    audit: L.layerGroup().addTo(map),
    search: L.layerGroup().addTo(map),
  };
  L.control.layers(null, {
    "tracks": layers.tracks, "camera ellipses (1σ)": layers.ellipses, "cameras": layers.cameras,
    "measured points": layers.measured, "relocalised photos": layers.relocalised, "audit": layers.audit,
  }, { collapsed: true }).addTo(map);

  const state = {
    images: [], drives: new Map(), pair: null, epipolar: null, mode: "point",
    pending: null, // a refused left pixel waiting for its right pixel by hand: {left_px}
    points: [], // distance/polygon vertices: {spec, answer}
    observations: [], // n-ray: {image_id, px, pair_id, side}
    marks: [], // this session's measured points: {pair_id, left_px, right_px}
    last: null, // the last point answer shown: {left_px, right_px}
    cameraMarkers: new Map(), // pair id -> {marker: its circle marker, colors: its pose source's colours}
  };

  async function loadImages() {
    const all = [];
    let url = "/api/v1/images?limit=1000";
    while (url) {
      const r = await getJSON(url);
      if (!r.ok) throw new Error(problemText(r.body));
      all.push(...r.body.items);
      url = r.body.next ? samePath(r.body.next) : null;
    }
    return all;
  }

  /** Map colours of a camera by the source of its pose: adjusted (after `mri3d adjust`) against the rest. */
  const POSE_COLORS = { adjusted: { color: "#00441b", fillColor: "#41ab5d", ellipse: "#238b45" },
    other: { color: "#08306b", fillColor: "#6baed6", ellipse: "#2166ac" } };
  const poseColors = (source) => POSE_COLORS[source === "adjusted" ? "adjusted" : "other"];

  async function drawDrives() {
    const images = await loadImages();
    state.images = images;
    const byDrive = new Map();
    for (const im of images) {
      if (!byDrive.has(im.drive_id)) byDrive.set(im.drive_id, []);
      byDrive.get(im.drive_id).push(im);
      if (!state.drives.has(im.drive_id)) state.drives.set(im.drive_id, { id: im.drive_id, name: im.drive || `drive ${im.drive_id}` });
    }
    const bounds = [];
    for (const [driveId, list] of byDrive) {
      const lefts = list.filter((im) => im.camera !== "right" && im.lat_deg !== null)
        .sort((a, b) => a.time_since_origin_s - b.time_since_origin_s);
      const line = lefts.map((im) => [im.lat_deg, im.lon_deg]);
      bounds.push(...line);
      L.polyline(line, { color: "#2166ac", weight: 3, opacity: 0.8, className: "mri3d-track" })
        .bindTooltip(state.drives.get(driveId).name).addTo(layers.tracks);
    }
    // Every left camera with its heading and 1-sigma ellipse, all from the listing (no request per image).
    const lefts = images.filter((im) => im.camera !== "right" && im.lat_deg !== null);
    const sources = new Set();
    for (const im of lefts) {
      const source = im.pose_source || "unknown", c = poseColors(source);
      sources.add(source);
      if (im.covariance_en_m2 && im.yaw_deg !== undefined && im.yaw_deg !== null) {
        const yaw = im.yaw_deg * Math.PI / 180;
        drawCameraEN(im.lat_deg, im.lon_deg, [Math.cos(yaw), Math.sin(yaw)], im.covariance_en_m2, c.ellipse,
          layers.ellipses, `mri3d-camera-ellipse mri3d-pose-${source}`);
      }
      const m = L.circleMarker([im.lat_deg, im.lon_deg], { radius: 4, color: c.color, weight: 1, fillColor: c.fillColor,
        fillOpacity: 0.9, className: `mri3d-camera mri3d-pose-${source}`, bubblingMouseEvents: false })
        .bindTooltip(`pair ${im.pair_id ?? "–"} · image ${im.id} · ${source} pose`).addTo(layers.cameras);
      if (im.pair_id) {
        m.on("click", () => openPair(im.pair_id));
        state.cameraMarkers.set(im.pair_id, { marker: m, colors: c });
      }
    }
    if (bounds.length) map.fitBounds(L.latLngBounds(bounds).pad(0.1), { maxZoom: 21 });
    highlightCurrentCamera();
    fillDriveSelects();
    poseLegend(sources);
    mapEl.dataset.cameras = String(lefts.length);
    mapEl.dataset.ready = "true";
    setStatus(`${images.length} images, ${byDrive.size} drive(s)`);
  }

  /** The legend's line on pose sources: how many cameras have adjusted poses and how they are drawn. */
  function poseLegend(sources) {
    const box = $("[data-role=pose-legend]");
    const adjusted = state.images.filter((im) => im.camera !== "right" && im.pose_source === "adjusted").length;
    const others = [...sources].filter((s) => s !== "adjusted").sort();
    box.dataset.sources = [...sources].sort().join(",");
    box.dataset.adjusted = String(adjusted);
    box.replaceChildren(
      swatch(POSE_COLORS.other), document.createTextNode(` ${others.length ? others.join(" / ") : "direct"} pose   `),
      swatch(POSE_COLORS.adjusted), document.createTextNode(` adjusted pose (after mri3d adjust): ${adjusted} camera(s)`));
  }
  function swatch(c) {
    const s = document.createElement("span");
    s.className = "swatch"; s.style.background = c.fillColor; s.style.borderColor = c.color;
    return s;
  }

  /** A camera (or relocalised photo) on the map: 1-sigma ellipse and a heading tick of max(5 m, 2 sigma). */
  function drawCamera(lat, lon, R, cov, color, layer, className) {
    drawCameraEN(lat, lon, heading(R), cov, color, layer, className);
  }
  /** The same from a horizontal viewing direction (unit east, north) and a covariance whose first 2x2 block is
   * east/north (m^2). A className of several classes gets "-heading" on its first for the tick. */
  function drawCameraEN(lat, lon, [e, n], cov, color, layer, className) {
    const C = [[cov[0][0], cov[0][1]], [cov[1][0], cov[1][1]]];
    L.polygon(ellipseRing(lat, lon, C), { color, weight: 1, fillOpacity: 0.08, className, interactive: false }).addTo(layer);
    const len = Math.max(5, 2 * Math.sqrt(Math.max(C[0][0], C[1][1])));
    const [first, ...rest] = className.split(" ");
    L.polyline([[lat, lon], offset(lat, lon, e * len, n * len)], { color, weight: 2,
      className: [`${first}-heading`, ...rest].join(" "), interactive: false }).addTo(layer);
  }

  function fillDriveSelects() {
    for (const sel of [$("[data-role=search-drive]"), $("[data-role=audit-drive]")]) {
      const keep = sel.value;
      const first = sel.dataset.role === "search-drive" ? [["", "all"]] : [];
      sel.replaceChildren(...first.concat([...state.drives.values()].map((d) => [String(d.id), d.name]))
        .map(([v, t]) => el("option", { value: v, text: t })));
      if ([...sel.options].some((o) => o.value === keep)) sel.value = keep;
    }
  }

  // ---- pairs list and search ---------------------------------------------------------------------------------

  let nextPairs = null;
  async function searchPairs(append = false) {
    const list = $("[data-role=pair-list]");
    let url = nextPairs;
    if (!append) {
      const params = new URLSearchParams({ limit: "100" });
      const near = $("[data-role=search-near]").value.trim();
      const radius = $("[data-role=search-radius]").value.trim();
      const drive = $("[data-role=search-drive]").value;
      layers.search.clearLayers();
      if (near) {
        params.set("near", near.replace(/\s+/g, ""));
        params.set("radius_m", radius || "50");
        const [la, lo] = near.split(",").map(Number);
        if (Number.isFinite(la) && Number.isFinite(lo)) {
          L.circle([la, lo], { radius: Number(radius) || 50, color: "#444", weight: 1, dashArray: "4 4", fill: false,
            interactive: false }).addTo(layers.search);
        }
      }
      if (drive) params.set("drive", drive);
      url = `/api/v1/pairs?${params}`;
      list.replaceChildren();
    }
    const r = await getJSON(url);
    if (!r.ok) {
      $("[data-role=pair-count]").textContent = problemText(r.body);
      return;
    }
    const page = r.body;
    $("[data-role=pair-count]").textContent = `${page.total} pair(s)${page.total ? "; click one to open it" : ""}`;
    for (const p of page.items) {
      const dist = p.distance_m !== undefined ? ` · ${fmt(p.distance_m, 1)} m away` : "";
      list.append(el("li", { "data-pair-id": String(p.id), onclick: () => openPair(p.id),
        text: `pair ${p.id} · frame ${p.frame} · ${fmt(p.lat_deg, 6)}, ${fmt(p.lon_deg, 6)}${dist}` }));
    }
    nextPairs = page.next ? samePath(page.next) : null;
    $("[data-role=pair-more]").hidden = !nextPairs;
    markCurrentPair();
  }
  function markCurrentPair() {
    for (const li of document.querySelectorAll("[data-role=pair-list] li")) {
      li.classList.toggle("current", state.pair && li.dataset.pairId === String(state.pair.id));
    }
  }

  $("[data-role=pair-search]").addEventListener("submit", (ev) => { ev.preventDefault(); searchPairs(false); });
  $("[data-role=search-clear]").addEventListener("click", () => {
    $("[data-role=search-near]").value = ""; $("[data-role=search-drive]").value = ""; searchPairs(false);
  });
  $("[data-role=pair-more]").addEventListener("click", () => searchPairs(true));
  map.on("click", (ev) => {
    $("[data-role=search-near]").value = `${ev.latlng.lat.toFixed(7)},${ev.latlng.lng.toFixed(7)}`;
    searchPairs(false);
  });

  // ---- an image view: fit, wheel zoom, drag pan ------------------------------------------------------------

  class ImageView {
    constructor(canvas, onClick) {
      this.canvas = canvas; this.ctx = canvas.getContext("2d"); this.onClick = onClick;
      this.img = null; this.w = 0; this.h = 0; this.s = 1; this.ox = 0; this.oy = 0; this.fitted = true;
      this.drag = null; this.overlays = () => [];
      canvas.addEventListener("pointerdown", (e) => this.down(e));
      canvas.addEventListener("pointermove", (e) => this.move(e));
      canvas.addEventListener("pointerup", (e) => this.up(e));
      canvas.addEventListener("pointercancel", (e) => {
        if (this.touches) this.touches.delete(e.pointerId);
        this.pinch = null; this.cancelDrag();
      });
      canvas.addEventListener("wheel", (e) => this.wheel(e), { passive: false });
      new ResizeObserver(() => this.resize()).observe(canvas);
    }
    async load(url, isCurrent = () => true) {
      const img = new Image();
      const source = await imageSource(url);
      img.src = source.src;
      try { await img.decode(); } finally { source.release(); }
      if (!isCurrent()) return; // another pair was opened meanwhile
      this.img = img; this.w = img.naturalWidth; this.h = img.naturalHeight;
      this.resize(true);
    }
    clear() { this.img = null; this.draw(); }
    resize(refit = false) {
      const dpr = window.devicePixelRatio || 1;
      const W = this.canvas.clientWidth, H = this.canvas.clientHeight;
      if (this.canvas.width !== Math.round(W * dpr) || this.canvas.height !== Math.round(H * dpr)) {
        this.canvas.width = Math.round(W * dpr); this.canvas.height = Math.round(H * dpr);
      }
      if (refit || this.fitted) this.fit(); else this.draw();
    }
    fit() {
      const W = this.canvas.clientWidth, H = this.canvas.clientHeight;
      if (this.img) {
        this.s = Math.min(W / this.w, H / this.h);
        this.ox = (W - this.w * this.s) / 2; this.oy = (H - this.h * this.s) / 2;
      }
      this.fitted = true;
      this.draw();
    }
    toImage(x, y) { return [(x - this.ox) / this.s - 0.5, (y - this.oy) / this.s - 0.5]; }
    toCanvas(u, v) { return [this.ox + (u + 0.5) * this.s, this.oy + (v + 0.5) * this.s]; }
    local(e) { const r = this.canvas.getBoundingClientRect(); return [e.clientX - r.left, e.clientY - r.top]; }
    down(e) {
      if (e.button !== 0 || !this.img) return;
      try { this.canvas.setPointerCapture(e.pointerId); } catch (_) { /* not an active pointer (synthetic) */ }
      const [x, y] = this.local(e);
      this.touches = this.touches || new Map();
      this.touches.set(e.pointerId, [x, y]);
      if (this.touches.size === 2) { // a second finger: pinch zoom, no click
        const [a, b] = [...this.touches.values()];
        this.pinch = { d: Math.hypot(a[0] - b[0], a[1] - b[1]) || 1, s: this.s, ox: this.ox, oy: this.oy,
          mx: (a[0] + b[0]) / 2, my: (a[1] + b[1]) / 2 };
        this.drag = null;
        return;
      }
      this.drag = { x, y, ox: this.ox, oy: this.oy, moved: false, id: e.pointerId };
    }
    move(e) {
      if (this.pinch && this.touches && this.touches.has(e.pointerId)) {
        this.touches.set(e.pointerId, this.local(e));
        const [a, b] = [...this.touches.values()];
        const f = Math.hypot(a[0] - b[0], a[1] - b[1]) / this.pinch.d;
        const p = this.pinch;
        this.s = p.s * f; this.ox = p.mx - (p.mx - p.ox) * f; this.oy = p.my - (p.my - p.oy) * f;
        this.fitted = false; this.draw();
        return;
      }
      if (!this.drag) return;
      const [x, y] = this.local(e);
      if (!this.drag.moved && Math.hypot(x - this.drag.x, y - this.drag.y) < 4) return;
      this.drag.moved = true; this.canvas.classList.add("panning");
      this.ox = this.drag.ox + (x - this.drag.x); this.oy = this.drag.oy + (y - this.drag.y);
      this.fitted = false; this.draw();
    }
    up(e) {
      if (this.touches) this.touches.delete(e.pointerId);
      if (this.pinch) { if (!this.touches || this.touches.size < 2) this.pinch = null; return; }
      if (!this.drag) return;
      const d = this.drag; this.drag = null; this.canvas.classList.remove("panning");
      if (d.moved) return;
      const [u, v] = this.toImage(...this.local(e));
      if (u < -0.5 || v < -0.5 || u > this.w - 0.5 || v > this.h - 0.5) return;
      this.onClick(u, v);
    }
    /** Esc during a drag: back to where it started. Returns true if there was a drag to cancel. */
    cancelDrag() {
      if (!this.drag) return false;
      if (this.drag.moved) { this.ox = this.drag.ox; this.oy = this.drag.oy; }
      try { this.canvas.releasePointerCapture(this.drag.id); } catch (_) { /* already released */ }
      this.drag = null; this.canvas.classList.remove("panning"); this.draw();
      return true;
    }
    wheel(e) {
      if (!this.img) return;
      e.preventDefault();
      const [x, y] = this.local(e);
      const fitS = Math.min(this.canvas.clientWidth / this.w, this.canvas.clientHeight / this.h);
      const s = Math.min(Math.max(this.s * Math.exp(-e.deltaY * 0.0015), fitS * 0.5), 40);
      const f = s / this.s;
      this.ox = x - (x - this.ox) * f; this.oy = y - (y - this.oy) * f; this.s = s;
      this.fitted = false; this.draw();
    }
    zoomBy(f) {
      const x = this.canvas.clientWidth / 2, y = this.canvas.clientHeight / 2;
      this.ox = x - (x - this.ox) * f; this.oy = y - (y - this.oy) * f; this.s *= f; this.fitted = false; this.draw();
    }
    publish() {
      this.canvas.dataset.view = JSON.stringify({ scale: this.s, offset_x: this.ox, offset_y: this.oy,
        image_width: this.w, image_height: this.h, css_width: this.canvas.clientWidth,
        css_height: this.canvas.clientHeight, fitted: this.fitted, loaded: !!this.img });
    }
    draw() {
      const dpr = window.devicePixelRatio || 1, ctx = this.ctx;
      ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
      ctx.fillStyle = "#20242b";
      ctx.fillRect(0, 0, this.canvas.clientWidth, this.canvas.clientHeight);
      if (this.img) {
        ctx.imageSmoothingEnabled = this.s < 2;
        ctx.drawImage(this.img, this.ox, this.oy, this.w * this.s, this.h * this.s);
        for (const o of this.overlays()) this.drawOverlay(o);
      } else if (this.placeholder) {
        ctx.fillStyle = "#9aa3ad"; ctx.font = "14px system-ui, sans-serif"; ctx.textAlign = "center";
        ctx.fillText(this.placeholder, this.canvas.clientWidth / 2, this.canvas.clientHeight / 2);
      }
      this.publish();
    }
    drawOverlay(o) {
      const ctx = this.ctx;
      ctx.save();
      ctx.strokeStyle = o.color; ctx.fillStyle = o.color; ctx.lineWidth = o.width || 1.5;
      if (o.type === "line") { // a u + b v + c = 0, clipped to the image
        const [a, b, c] = o.abc, pts = [];
        const W = this.w - 0.5, H = this.h - 0.5;
        if (Math.abs(b) > 1e-12) { for (const u of [-0.5, W]) { const v = -(a * u + c) / b; if (v >= -0.5 && v <= H) pts.push([u, v]); } }
        if (Math.abs(a) > 1e-12) { for (const v of [-0.5, H]) { const u = -(b * v + c) / a; if (u >= -0.5 && u <= W) pts.push([u, v]); } }
        if (pts.length >= 2) {
          ctx.setLineDash([6, 4]); ctx.beginPath();
          ctx.moveTo(...this.toCanvas(...pts[0])); ctx.lineTo(...this.toCanvas(...pts[pts.length - 1])); ctx.stroke();
        }
      } else if (o.type === "point") {
        const [x, y] = this.toCanvas(o.u, o.v), r = 7;
        ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI); ctx.stroke();
        ctx.beginPath(); ctx.moveTo(x - r - 4, y); ctx.lineTo(x - 2, y); ctx.moveTo(x + 2, y); ctx.lineTo(x + r + 4, y);
        ctx.moveTo(x, y - r - 4); ctx.lineTo(x, y - 2); ctx.moveTo(x, y + 2); ctx.lineTo(x, y + r + 4); ctx.stroke();
        if (o.label) {
          ctx.font = "12px system-ui, sans-serif"; ctx.lineWidth = 3; ctx.strokeStyle = "rgba(0,0,0,.7)";
          ctx.strokeText(o.label, x + 9, y - 9); ctx.fillText(o.label, x + 9, y - 9);
        }
      } else if (o.type === "path") {
        if (o.dash) ctx.setLineDash(o.dash);
        ctx.beginPath();
        o.pts.forEach((p, i) => (i ? ctx.lineTo(...this.toCanvas(...p)) : ctx.moveTo(...this.toCanvas(...p))));
        if (o.closed) ctx.closePath();
        ctx.stroke();
      }
      ctx.restore();
    }
  }

  const leftView = new ImageView($("[data-role=left-image]"), (u, v) => onLeftClick(u, v));
  const rightView = new ImageView($("[data-role=right-image]"), (u, v) => onRightClick(u, v));
  leftView.placeholder = "Open a pair from the map or the list";
  rightView.placeholder = "";
  leftView.overlays = () => overlaysFor("left");
  rightView.overlays = () => overlaysFor("right");
  const redraw = () => { leftView.draw(); rightView.draw(); };

  /** The epipolar line or curve in the right image of left pixel leftPx (cached: the curve takes a few ms). */
  function epipolarOf(leftPx) {
    const p = state.pair;
    if (!p) return null;
    const size = p.right.camera.size_px || (rightView.img ? [rightView.w, rightView.h] : null);
    if (!size) return null;
    const key = `${p.id}:${leftPx[0]}:${leftPx[1]}:${size[0]}x${size[1]}`;
    if (!state.epipolar || state.epipolar.key !== key) state.epipolar = { key, value: epipolar(p, leftPx, size) };
    return state.epipolar.value;
  }

  function overlaysFor(side) {
    const p = state.pair, out = [];
    if (!p) return out;
    const here = (m) => m.pair_id === p.id;
    for (const m of state.marks.filter(here)) {
      if (side === "left") out.push({ type: "point", u: m.left_px[0], v: m.left_px[1], color: "#fdb863", label: m.label });
      else if (m.right_px) out.push({ type: "point", u: m.right_px[0], v: m.right_px[1], color: "#fdb863", label: m.label });
    }
    const vertices = state.points.filter((q) => q.spec.pair_id === p.id);
    if (vertices.length >= 2 && side === "left") {
      out.push({ type: "path", pts: vertices.map((q) => q.spec.left_px), closed: state.mode === "polygon" && $("[data-role=closed]").checked,
        color: "#fdb863", width: 1 });
    }
    const focus = state.pending || state.last;
    if (focus && focus.pair_id === p.id) {
      if (side === "left") out.push({ type: "point", u: focus.left_px[0], v: focus.left_px[1], color: "#e66100", width: 2.5 });
      else {
        const epi = epipolarOf(focus.left_px);
        if (epi && epi.type === "line") out.push({ type: "line", abc: epi.abc, color: "#4dd0e1", width: 1.5 });
        else if (epi) for (const pts of epi.lines) out.push({ type: "path", pts, dash: [6, 4], color: "#4dd0e1", width: 1.5 });
        if (focus.right_px) out.push({ type: "point", u: focus.right_px[0], v: focus.right_px[1], color: "#e66100", width: 2.5 });
      }
    }
    for (const [i, o] of state.observations.entries()) {
      const imageId = side === "left" ? p.left.id : p.right.id;
      if (o.image_id === imageId) out.push({ type: "point", u: o.px[0], v: o.px[1], color: "#b2abd2", label: `ray ${i + 1}` });
    }
    return out;
  }

  // ---- the pair view ---------------------------------------------------------------------------------------

  let openToken = 0;
  /** The open pair's camera on the map in orange and larger, the others in their pose source's colour (called when
   * a pair opens and when the cameras are drawn, whichever comes last). */
  function highlightCurrentCamera() {
    const current = state.pair ? state.pair.id : null;
    for (const [pid, { marker, colors }] of state.cameraMarkers) {
      marker.setStyle(pid === current ? { fillColor: "#e66100", radius: 7 } : { fillColor: colors.fillColor, radius: 4 });
    }
  }

  /** The pair header's pose source: "adjusted" (after mri3d adjust) is marked like its cameras on the map. */
  function showPoseSource(pair) {
    const el = $("[data-role=pair-pose-source]");
    const l = pair.left.pose_source, r = pair.right.pose_source;
    const source = l === r ? l : `${l} / ${r}`;
    el.hidden = false;
    el.dataset.poseSource = source;
    el.className = `pose-source ${l === "adjusted" && r === "adjusted" ? "pose-adjusted" : l === "adjusted" || r === "adjusted" ? "pose-mixed" : "pose-other"}`;
    el.textContent = `${source} poses`;
    el.title = l === "adjusted" || r === "adjusted" ? "poses from the drive's bundle adjustment (mri3d adjust)"
      : "poses as ingested (not adjusted)";
  }

  async function openPair(id) {
    setStatus(`opening pair ${id}…`);
    const asked = ++openToken;
    const r = await getJSON(`/api/v1/pairs/${encodeURIComponent(id)}`);
    if (asked !== openToken) return; // another pair was asked for meanwhile
    if (!r.ok) { setStatus(problemText(r.body)); hint(problemText(r.body), true); return; }
    const pair = r.body;
    state.pair = pair; state.epipolar = null; state.pending = null; state.last = null;
    $("[data-role=pair-title]").textContent = `pair ${pair.id} · ${pair.drive} · frame ${pair.frame} · ` +
      `baseline ${fmt(pair.baseline_m, 3)} m`;
    showPoseSource(pair);
    $("[data-role=pair-audit]").disabled = false;
    const crs = $("[data-role=crs]");
    if (!crs.value) crs.value = utmEpsg(pair.left.position.lat_deg, pair.left.position.lon_deg);
    const url = new URL(location.href);
    url.searchParams.set("pair", String(pair.id));
    history.replaceState(null, "", url.pathname + url.search);
    highlightCurrentCamera();
    markCurrentPair();
    const views = $("[data-role=pair-view]");
    views.dataset.pairId = String(pair.id); views.dataset.ready = "false";
    const token = ++openToken, isCurrent = () => token === openToken;
    try {
      await Promise.all([leftView.load(`/api/v1/images/${pair.left.id}/file`, isCurrent),
        rightView.load(`/api/v1/images/${pair.right.id}/file`, isCurrent)]);
    } catch (err) {
      hint(`could not load the images of pair ${pair.id}: ${err.message}`, true);
      return;
    }
    if (!isCurrent()) return;
    views.dataset.ready = "true";
    setStatus(`pair ${pair.id} open`);
    modeHint();
  }

  function hint(text, warn = false) {
    const h = $("[data-role=hint]");
    h.textContent = text; h.classList.toggle("warn", warn);
  }
  function modeHint() {
    if (!state.pair && state.mode !== "nray") return;
    const n = state.points.length;
    const texts = {
      point: "Click a point in the left image: its match, the epipolar line and the answer follow. Wheel: zoom; drag: pan; Esc: cancel; F: fit.",
      distance: n ? "Now click the second point (Esc: start again)." : "Distance and height difference: click the first point in the left image.",
      polygon: `Polygon: click the vertices in the left image (${n} so far), then Compute or Enter (Esc: start again).`,
      nray: `n-ray: click the same point in two or more images, of this pair or of others (${state.observations.length} so far), then Compute (Esc: start again).`,
    };
    hint(texts[state.mode]);
  }

  function currentCrs() { return $("[data-role=crs]").value.trim(); }

  function onLeftClick(u, v) {
    if (!state.pair) return;
    if (state.mode === "nray") return addObservation(state.pair.left.id, u, v);
    measurePoint({ pair_id: state.pair.id, left_px: [u, v] });
  }
  function onRightClick(u, v) {
    if (!state.pair) return;
    if (state.mode === "nray") return addObservation(state.pair.right.id, u, v);
    if (state.pending && state.pending.pair_id === state.pair.id) {
      measurePoint({ pair_id: state.pair.id, left_px: state.pending.left_px, right_px: [u, v] });
    } else {
      hint("Click the point in the left image first; the right pixel is matched (or, after a refusal, clicked here by hand).");
    }
  }

  let busy = false;
  async function measurePoint(spec) {
    if (busy) return;
    busy = true;
    const body = { ...spec };
    const crs = currentCrs();
    if (crs) body.crs = crs;
    hint("measuring…");
    try {
      const r = await postJSON("/api/v1/measure/point", body);
      if (!r.ok) {
        state.pending = { pair_id: spec.pair_id, left_px: spec.left_px };
        state.last = null;
        logRefusal("point", body, r);
        showRefusal(r.body, "Click the matching pixel in the right image by hand (along the dashed epipolar line), or Esc to cancel.");
        hint(`Refused: ${r.body.detail || r.status}. Click the right pixel by hand, or Esc.`, true);
        redraw();
        return;
      }
      const a = r.body;
      state.pending = null;
      const label = `P${state.marks.length + 1}`;
      const mark = { pair_id: spec.pair_id, left_px: spec.left_px, right_px: a.right_px, label };
      state.marks.push(mark); state.last = mark;
      showPoint(a, spec, label);
      placePoint(a, label);
      logAnswer("point", body, a, `${label}: ${fmt(a.position.lat_deg, 8)}, ${fmt(a.position.lon_deg, 8)}, h ${fmt(a.position.h_m, 3)} m`);
      if (state.mode === "distance" || state.mode === "polygon") {
        state.points.push({ spec: { pair_id: spec.pair_id, left_px: spec.left_px, ...(spec.right_px ? { right_px: spec.right_px } : {}) }, answer: a });
        if (state.mode === "distance" && state.points.length === 2) await computeDistance();
      }
      redraw();
      modeHint();
    } finally {
      busy = false;
    }
  }

  function addObservation(imageId, u, v) {
    state.observations.push({ image_id: imageId, px: [u, v], pair_id: state.pair.id });
    redraw(); modeHint();
  }

  async function computeDistance() {
    const [a, b] = state.points;
    const body = { a: a.spec, b: b.spec };
    const r = await postJSON("/api/v1/measure/distance", body);
    state.points = [];
    if (!r.ok) { logRefusal("distance", body, r); showRefusal(r.body); return; }
    const d = r.body;
    L.polyline([[d.a.position.lat_deg, d.a.position.lon_deg], [d.b.position.lat_deg, d.b.position.lon_deg]],
      { color: "#e66100", weight: 2, className: "mri3d-distance" }).addTo(layers.measured);
    const out = $("[data-role=result]");
    out.replaceChildren(el("p", { class: "big", text: `distance ${fmt(d.distance_m, 3)} ± ${fmt(d.sigma_distance_m, 3)} m` }),
      table([
        ["horizontal", `${fmt(d.horizontal_distance_m, 3)} ± ${fmt(d.sigma_horizontal_distance_m, 3)} m`],
        ["height difference (b − a)", `${fmt(d.height_difference_m, 3)} ± ${fmt(d.sigma_height_difference_m, 3)} m`],
        ["σ if the poses were independent", `${fmt(d.sigma_distance_if_uncorrelated_m, 3)} m`],
        ["a", `${fmt(d.a.position.lat_deg, 8)}, ${fmt(d.a.position.lon_deg, 8)}, h ${fmt(d.a.position.h_m, 3)} m`],
        ["b", `${fmt(d.b.position.lat_deg, 8)}, ${fmt(d.b.position.lon_deg, 8)}, h ${fmt(d.b.position.h_m, 3)} m`],
      ]));
    logAnswer("distance", body, d, `distance ${fmt(d.distance_m, 3)} ± ${fmt(d.sigma_distance_m, 3)} m, Δh ${fmt(d.height_difference_m, 3)} ± ${fmt(d.sigma_height_difference_m, 3)} m`);
  }

  async function computePolygon() {
    const closed = $("[data-role=closed]").checked;
    if (state.points.length < (closed ? 3 : 2)) { hint(`A ${closed ? "polygon needs three" : "polyline needs two"} or more points.`, true); return; }
    const body = { points: state.points.map((q) => q.spec), closed };
    const r = await postJSON("/api/v1/measure/polygon", body);
    state.points = [];
    redraw();
    if (!r.ok) { logRefusal("polygon", body, r); showRefusal(r.body); return; }
    const g = r.body;
    const ring = g.points.map((q) => [q.position.lat_deg, q.position.lon_deg]);
    (closed ? L.polygon(ring, { color: "#e66100", weight: 2, fillOpacity: 0.15, className: "mri3d-polygon" })
      : L.polyline(ring, { color: "#e66100", weight: 2, className: "mri3d-polygon" })).addTo(layers.measured);
    const rows = closed ? [
      ["area (horizontal)", `${fmt(g.area_horizontal_m2, 3)} ± ${fmt(g.sigma_area_horizontal_m2, 3)} m²`],
      ["area (3D, planar)", `${fmt(g.area_3d_m2, 3)} ± ${fmt(g.sigma_area_3d_m2, 3)} m²`],
      ["perimeter", `${fmt(g.perimeter_m, 3)} ± ${fmt(g.sigma_perimeter_m, 3)} m`],
    ] : [["length", `${fmt(g.length_m, 3)} ± ${fmt(g.sigma_length_m, 3)} m`]];
    rows.push(["vertices", String(g.points.length)]);
    $("[data-role=result]").replaceChildren(el("p", { class: "big", text: closed ? "polygon" : "polyline" }), table(rows));
    logAnswer("polygon", body, g, closed ? `area ${fmt(g.area_horizontal_m2, 2)} ± ${fmt(g.sigma_area_horizontal_m2, 2)} m², perimeter ${fmt(g.perimeter_m, 2)} m`
      : `length ${fmt(g.length_m, 3)} ± ${fmt(g.sigma_length_m, 3)} m`);
    modeHint();
  }

  async function computeRays() {
    if (state.observations.length < 2) { hint("n-ray needs the point in two or more images.", true); return; }
    const body = { observations: state.observations.map((o) => ({ image_id: o.image_id, px: o.px })) };
    const crs = currentCrs();
    if (crs) body.crs = crs;
    const r = await postJSON("/api/v1/measure/points", body);
    state.observations = [];
    redraw();
    if (!r.ok) { logRefusal("points", body, r); showRefusal(r.body); return; }
    const label = `R${document.querySelectorAll("[data-kind=points]").length + 1}`;
    showPoint(r.body, null, label);
    placePoint(r.body, label);
    logAnswer("points", body, r.body, `${label} (${body.observations.length} rays): ${fmt(r.body.position.lat_deg, 8)}, ${fmt(r.body.position.lon_deg, 8)}, h ${fmt(r.body.position.h_m, 3)} m`);
    modeHint();
  }

  function table(rows) {
    return el("table", {}, ...rows.map(([k, v]) => el("tr", {}, el("th", { text: k }), el("td", { class: "num", text: v }))));
  }

  function showPoint(a, spec, label) {
    const p = a.position, s = a.sigma_enu_m, rows = [
      ["WGS 84", `${fmt(p.lat_deg, 8)}°, ${fmt(p.lon_deg, 8)}°, h ${fmt(p.h_m, 3)} m (ellipsoidal)`],
      ["σ east, north, up", `${fmt(s[0])}, ${fmt(s[1])}, ${fmt(s[2])} m`],
      ["σ from the image only", a.sigma_image_only_enu_m.map((x) => fmt(x)).join(", ") + " m"],
    ];
    if (p.crs) {
      rows.push([p.crs, `${p.crs_xyz.map((x) => fmt(x, 3)).join(", ")}`]);
      if (a.sigma_crs) rows.push([`σ ${p.crs}`, a.sigma_crs.map((x) => fmt(x, 3)).join(", ")]);
      if (p.crs_transformation) rows.push(["transformation", p.crs_transformation]);
    }
    if (a.y_parallax_px !== undefined) rows.push(["y-parallax", `${fmt(a.y_parallax_px, 2)} px = ${fmt(a.y_parallax_m, 4)} m`]);
    rows.push(["range", a.range_m.map((x) => fmt(x, 2)).join(" / ") + " m"]);
    rows.push(["intersection angle", `${fmt(a.intersection_angle_deg, 2)}°`]);
    if (spec) rows.push(["left / right pixel", `${spec.left_px.map((x) => fmt(x, 1)).join(", ")} / ${a.right_px.map((x) => fmt(x, 2)).join(", ")}`]);
    if (a.match_score !== undefined) rows.push(["match", a.match_score === null ? "right pixel given" : `NCC ${fmt(a.match_score, 3)} (next best ${fmt(a.match_second_score, 3)}), σ ${fmt(a.sigma_px, 2)} px`]);
    if (a.dop) rows.push(["DOP (m/px)", `PDOP ${fmt(a.dop.PDOP, 3)}`]);
    rows.push(["images", a.image_ids.join(", ")]);
    $("[data-role=result]").replaceChildren(el("p", { class: "big", text: `${label}` }), table(rows));
  }

  function placePoint(a, label) {
    const p = a.position, C = a.covariance_enu_m2;
    L.polygon(ellipseRing(p.lat_deg, p.lon_deg, C), { color: "#e66100", weight: 1.5, fillOpacity: 0.12,
      className: "mri3d-point-ellipse", interactive: false }).addTo(layers.measured);
    L.circleMarker([p.lat_deg, p.lon_deg], { radius: 4, color: "#e66100", fillColor: "#fdb863", fillOpacity: 1,
      className: "mri3d-point" }).bindTooltip(label, { permanent: true, direction: "right", className: "map-label" })
      .addTo(layers.measured);
  }

  function showRefusal(problem, extra = "") {
    const out = $("[data-role=result]");
    out.replaceChildren(el("div", { class: "refusal" }, el("strong", { text: `${problem.title || "Refused"} (${problem.status})` }),
      el("p", { text: problem.detail || "" }), ...(extra ? [el("p", { text: extra })] : [])));
  }

  function logAnswer(kind, request, answer, text) {
    $("[data-role=log]").append(el("li", { "data-role": "measurement", "data-kind": kind,
      "data-json": JSON.stringify(answer), "data-request": JSON.stringify(request), text }));
  }
  function logRefusal(kind, request, r, where = "[data-role=log]") {
    $(where).append(el("li", { "data-role": "refusal", "data-kind": kind, "data-status": String(r.status),
      "data-json": JSON.stringify(r.body), "data-request": JSON.stringify(request),
      text: `${kind} refused: ${r.body && r.body.detail ? r.body.detail : r.status}` }));
  }

  // ---- toolbar and keyboard --------------------------------------------------------------------------------

  for (const radio of document.querySelectorAll("input[name=mode]")) {
    radio.addEventListener("change", () => {
      state.mode = radio.value; state.points = []; state.pending = null;
      $("[data-role=compute]").hidden = !(state.mode === "polygon" || state.mode === "nray");
      $("[data-role=closed-wrap]").hidden = state.mode !== "polygon";
      redraw(); modeHint();
    });
  }
  $("[data-role=compute]").addEventListener("click", () => (state.mode === "polygon" ? computePolygon() : computeRays()));
  $("[data-role=clear]").addEventListener("click", () => {
    state.points = []; state.pending = null; state.last = null; state.marks = []; state.observations = [];
    layers.measured.clearLayers(); $("[data-role=result]").replaceChildren(); redraw(); modeHint();
  });
  $("[data-role=fit]").addEventListener("click", () => { leftView.fit(); rightView.fit(); });
  $("[data-role=pair-audit]").addEventListener("click", () => auditPair());

  function cancel() {
    if (leftView.cancelDrag() || rightView.cancelDrag()) return;
    if (state.pending) { state.pending = null; hint("Cancelled."); redraw(); return; }
    if (state.points.length || state.observations.length) { state.points = []; state.observations = []; hint("Cancelled."); redraw(); return; }
    modeHint();
  }
  document.addEventListener("keydown", (e) => {
    const typing = ["INPUT", "TEXTAREA", "SELECT"].includes(document.activeElement && document.activeElement.tagName);
    if (e.key === "Escape") { cancel(); return; }
    if (typing) return;
    if (e.key === "f" || e.key === "F") { leftView.fit(); rightView.fit(); }
    else if (e.key === "+" || e.key === "=") { leftView.zoomBy(1.25); rightView.zoomBy(1.25); }
    else if (e.key === "-") { leftView.zoomBy(0.8); rightView.zoomBy(0.8); }
    else if (e.key === "Enter" && (state.mode === "polygon" || state.mode === "nray")) {
      (state.mode === "polygon" ? computePolygon : computeRays)();
    }
  });

  // ---- relocalisation --------------------------------------------------------------------------------------

  const photoInput = $("[data-role=relocalize-photo]");
  const drop = $("[data-role=relocalize-drop]");
  photoInput.addEventListener("change", () => { if (photoInput.files[0]) relocalise(photoInput.files[0]); });
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault(); drop.classList.remove("over");
    const f = e.dataTransfer && e.dataTransfer.files[0];
    if (f) relocalise(f);
  });
  $("[data-role=relocalize-camera-file]").addEventListener("change", async (e) => {
    const f = e.target.files[0];
    if (f) $("[data-role=relocalize-camera]").value = (await f.text()).trim();
  });

  function cameraPart() {
    const text = $("[data-role=relocalize-camera]").value.trim();
    if (!text) return null;
    const parsed = JSON.parse(text); // a SyntaxError is shown to the user
    const cam = Array.isArray(parsed) ? { K: parsed } : parsed;
    if (!Array.isArray(cam.K) || cam.K.length !== 3 || cam.K.some((r) => !Array.isArray(r) || r.length !== 3)) {
      throw new Error("the camera needs K as a 3x3 matrix");
    }
    return cam;
  }

  let thumbUrl = null;
  async function relocalise(file) {
    const out = $("[data-role=relocalize-result]");
    const form = new FormData();
    form.append("photo", file, file.name || "photo");
    const request = { photo: file.name || "photo", size_bytes: file.size };
    try {
      const cam = cameraPart();
      if (cam) { form.append("camera", JSON.stringify(cam)); request.camera = cam; }
      const prior = $("[data-role=relocalize-prior]").value.trim();
      if (prior) {
        const [lat, lon] = prior.split(",").map(Number);
        const p = { lat_deg: lat, lon_deg: lon, radius_m: Number($("[data-role=relocalize-prior-radius]").value) || 100 };
        form.append("prior", JSON.stringify(p)); request.prior = p;
      }
    } catch (err) {
      out.replaceChildren(el("div", { class: "refusal", text: `camera: ${err.message}` }));
      return;
    }
    if (thumbUrl) URL.revokeObjectURL(thumbUrl);
    thumbUrl = URL.createObjectURL(file);
    const thumb = $("[data-role=relocalize-thumb]");
    thumb.src = thumbUrl; thumb.hidden = false; thumb.alt = file.name || "photo";
    out.replaceChildren(el("p", { text: `relocalising ${file.name || "the photo"}…` }));
    const r = await call("/api/v1/relocalize", { method: "POST", body: form });
    if (!r.ok) {
      const p = r.body;
      out.replaceChildren(el("div", { class: "refusal" }, el("strong", { text: `${p.title || "Refused"} (${r.status})` }), el("p", { text: p.detail || String(p) })));
      logRefusal("relocalization", request, r, "[data-role=relocalize-result]");
      return;
    }
    const a = r.body, pos = a.position;
    drawCamera(pos.lat_deg, pos.lon_deg, a.R_enu_from_cam, a.covariance.matrix, "#7b3294", layers.relocalised, "mri3d-reloc-ellipse");
    L.circleMarker([pos.lat_deg, pos.lon_deg], { radius: 6, color: "#7b3294", fillColor: "#c2a5cf", fillOpacity: 1, className: "mri3d-reloc" })
      .bindTooltip(file.name || "photo", { permanent: true, direction: "right", className: "map-label" }).addTo(layers.relocalised);
    map.setView([pos.lat_deg, pos.lon_deg], Math.max(map.getZoom(), 19));
    const s = a.sigma.enu_m, att = a.attitude_deg;
    out.replaceChildren(table([
      ["position", `${fmt(pos.lat_deg, 8)}°, ${fmt(pos.lon_deg, 8)}°, h ${fmt(pos.h_m, 3)} m`],
      ["σ east, north, up", `${fmt(s[0])}, ${fmt(s[1])}, ${fmt(s[2])} m`],
      ["heading (yaw) / pitch / roll", `${fmt(att.yaw, 2)}° / ${fmt(att.pitch, 2)}° / ${fmt(att.roll, 2)}°`],
      ["σ attitude", a.sigma.attitude_deg.map((x) => fmt(x, 2)).join(", ") + "°"],
      ["inliers", `${a.inliers} of ${a.correspondences} correspondences (${a.keypoints} keypoints)`],
      ["DOP", `PDOP ${fmt(a.dop.PDOP, 4)} m/px, ADOP ${fmt(a.dop.ADOP, 4)} °/px`],
      ["reprojection RMS", `${fmt(a.reprojection_rms_px, 2)} px`],
      ["focal", `${fmt(a.focal_px, 1)} px (${a.camera_source}${a.focal_estimated ? ", estimated" : ""})`],
    ]));
    const pairOf = new Map(state.images.map((im) => [im.id, im.pair_id]));
    out.append(el("p", { class: "note" }, "matched images (verified inliers): ",
      ...a.matched_images.flatMap((m, i) => {
        const pid = pairOf.get(m.image_id);
        const text = `${m.image_id} (${m.verified_inliers})`;
        const node = pid ? el("span", { class: "linkish", title: `open pair ${pid}`, onclick: () => openPair(pid), text })
          : el("span", { text });
        return i ? [", ", node] : [node];
      })));
    out.append(el("span", { "data-role": "relocalization", "data-json": JSON.stringify(a), "data-request": JSON.stringify(request),
      class: "note", text: `relocalised ${file.name || "photo"}` }));
  }

  // ---- audit -----------------------------------------------------------------------------------------------

  $("[data-role=audit-run]").addEventListener("click", () => auditDrive($("[data-role=audit-drive]").value));

  const SVG = "http://www.w3.org/2000/svg";
  const svg = (tag, attrs = {}, text) => {
    const n = document.createElementNS(SVG, tag);
    for (const [k, v] of Object.entries(attrs)) n.setAttribute(k, String(v));
    if (text !== undefined) n.textContent = text;
    return n;
  };

  async function auditDrive(drive) {
    if (!drive) return;
    const sum = $("[data-role=audit-summary]");
    sum.replaceChildren(el("p", { class: "note", text: "auditing… (SIFT on every pair)" }));
    const r = await getJSON(`/api/v1/audit/drives/${encodeURIComponent(drive)}`);
    if (!r.ok) { sum.replaceChildren(el("div", { class: "refusal", text: problemText(r.body) })); return; }
    const a = r.body, s = a.summary;
    sum.replaceChildren(table([
      ["pairs", `${s.pairs}: ${s.passing} passing, ${s.failing} failing`],
      ["y-parallax median |y|", `${fmt(s.y_parallax_median_abs_px.median, 2)} px (worst pair ${fmt(s.y_parallax_median_abs_px.max, 2)})`],
      ["y-parallax RMS", `${fmt(s.y_parallax_rms_px.median, 2)} px (worst pair ${fmt(s.y_parallax_rms_px.max, 2)}; limit ${a.thresholds.max_rms_px})`],
      ["tie points", String(s.tie_points)],
      ["median PDOP by range", Object.entries(s.pdop_median_by_range_m).map(([k, v]) => `${k} m: ${fmt(v, 2)}`).join(", ")],
    ]));
    drawAuditChart(a);
    showAdjustment(a.adjustment);
    const failing = $("[data-role=audit-failing]");
    const byId = new Map(a.pairs.map((p) => [p.pair_id, p]));
    failing.replaceChildren(...a.failing_pairs.map((f) => {
      const id = f.pair_id ?? f.id ?? f;
      const p = byId.get(id) || {};
      const reasons = (f.reasons || f.failures || p.failures || []).map((x) => (typeof x === "string" ? x : JSON.stringify(x))).join("; ");
      return el("li", { onclick: () => openPair(id), text: `pair ${id}${p.frame ? ` (frame ${p.frame})` : ""}: ${reasons}` });
    }));
    if (!a.failing_pairs.length) failing.replaceChildren(el("li", { class: "note", text: "no pair fails the thresholds" }));
    layers.audit.clearLayers();
    for (const p of a.pairs) {
      const bad = p.failures && p.failures.length;
      L.circleMarker([p.position.lat_deg, p.position.lon_deg], { radius: 3, weight: 0, fillOpacity: 1, fillColor: bad ? "#c0392b" : "#1a9850",
        className: "mri3d-audit", interactive: false }).addTo(layers.audit);
    }
  }

  /** The drive's latest adjustment run (mri3d adjust), as GET /audit/drives/<id> gives it under `adjustment`. */
  function showAdjustment(adj) {
    const box = $("[data-role=audit-adjustment]");
    box.dataset.runId = adj ? String(adj.run_id) : "";
    if (!adj) {
      box.replaceChildren(el("h3", { text: "Adjustment" }), el("p", { class: "note",
        text: "The drive has not been adjusted (mri3d adjust): its poses are the direct ones." }));
      return;
    }
    const rep = adj.report, res = rep.image_residuals_px, yp = rep.y_parallax_px, pc = rep.pose_corrections;
    const ba = (d, key, digits = 3) => (d && d.before && d.after ? `${fmt(d.before[key], digits)} → ${fmt(d.after[key], digits)}` : "–");
    const opts = Object.entries(adj.options || {}).filter(([, v]) => v !== null && !(Array.isArray(v) && !v.length))
      .map(([k, v]) => `${k}=${Array.isArray(v) ? v.join(",") : v}`).join(", ");
    const rows = [
      ["run", `${adj.run_id} (${adj.created_at}), ${adj.applied ? "applied" : "report only"}`],
      ["options", opts || "–"],
      ["exposures / observations / landmarks", `${rep.exposures} / ${rep.observations} (${rep.inlier_observations} inliers) / ${rep.landmarks}`],
      ["image residual RMS, before → after", `${ba(res, "rms")} px`],
      ["image residual median, before → after", `${ba(res, "median")} px`],
      ["y-parallax RMS, before → after", `${ba(yp, "rms")} px`],
      ["pose correction, position: median / max", pc && pc.position_m ? `${fmt(pc.position_m.median, 3)} / ${fmt(pc.position_m.max, 3)} m` : "–"],
      ["pose correction, rotation: median / max", pc && pc.rotation_deg ? `${fmt(pc.rotation_deg.median, 4)} / ${fmt(pc.rotation_deg.max, 4)}°` : "–"],
      ["iterations, σ0", `${rep.iterations}, ${fmt(rep.sigma0, 3)}`],
    ];
    if (rep.refused) rows.push(["refused", String(rep.refused.reason ?? JSON.stringify(rep.refused))]);
    const parts = [el("h3", { text: "Adjustment" }), table(rows)];
    const comp = [];
    const add = (block, pos, att, sp, sa, frame) => {
      if (!block) return;
      const vals = [...block[pos], ...block[att]], sig = [...block[sp], ...block[sa]];
      block.components.forEach((name, i) => comp.push(el("tr", { "data-component": name },
        el("th", { text: name }), el("td", { class: "num", text: fmt(vals[i], i < 3 ? 4 : 5) }),
        el("td", { class: "num", text: fmt(sig[i], i < 3 ? 4 : 5) }), el("td", { text: i < 3 ? "m" : "°" }),
        el("td", { text: block.determined && block.determined[name] ? "yes" : "no" }), el("td", { text: frame }))));
    };
    add(rep.bias, "position_m", "attitude_deg", "sigma_position_m", "sigma_attitude_deg", "ENU");
    add(rep.mount, "lever_arm_m", "boresight_deg", "sigma_lever_arm_m", "sigma_boresight_deg", "IMU");
    if (comp.length) {
      parts.push(el("p", { class: "note", text: "Navigation bias (ENU) and mount correction (IMU axes), with 1σ:" }),
        el("table", { "data-role": "adjustment-components" }, el("tr", {}, ...["component", "estimate", "1σ", "unit", "determined", "axes"]
          .map((t) => el("th", { text: t }))), ...comp));
    }
    box.replaceChildren(...parts);
  }

  function drawAuditChart(a) {
    const chart = $("[data-role=audit-chart]");
    chart.replaceChildren();
    const pairs = a.pairs.slice().sort((p, q) => p.time.since_origin_s - q.time.since_origin_s);
    // along-track distance from the ENU positions
    let along = 0;
    const xs = pairs.map((p, i) => {
      if (i) { const e0 = pairs[i - 1].position.enu_m, e1 = p.position.enu_m; along += Math.hypot(e1[0] - e0[0], e1[1] - e0[1]); }
      return along;
    });
    const X0 = 40, X1 = 410, xmax = Math.max(xs[xs.length - 1] || 1, 1e-9);
    const X = (x) => X0 + ((X1 - X0) * x) / xmax;
    const panel = (top, height, title, series, limit) => {
      const vals = series.flatMap((s) => s.values).filter(Number.isFinite).concat(limit ? [limit] : []);
      const ymax = Math.max(...vals, 1e-9) * 1.1;
      const Y = (y) => top + height - (height * y) / ymax;
      chart.append(svg("rect", { x: X0, y: top, width: X1 - X0, height, fill: "none", stroke: "#d5d9e0" }));
      chart.append(svg("text", { x: X0, y: top - 4 }, title));
      chart.append(svg("text", { x: X0 - 4, y: top + 8, "text-anchor": "end" }, fmt(ymax, ymax < 10 ? 2 : 1)));
      chart.append(svg("text", { x: X0 - 4, y: top + height, "text-anchor": "end" }, "0"));
      if (limit) chart.append(svg("line", { x1: X0, x2: X1, y1: Y(limit), y2: Y(limit), stroke: "#c0392b", "stroke-dasharray": "4 3" }));
      for (const s of series) {
        const pts = s.values.map((y, i) => [X(xs[i]), Y(y)]).filter(([, y]) => Number.isFinite(y));
        chart.append(svg("polyline", { points: pts.map((p) => p.join(",")).join(" "), fill: "none", stroke: s.color, "stroke-width": 1.5 }));
        s.values.forEach((y, i) => {
          if (!Number.isFinite(y)) return;
          const bad = pairs[i].failures && pairs[i].failures.length;
          const c = svg("circle", { cx: X(xs[i]), cy: Y(y), r: bad ? 4 : 2.5, fill: bad ? "#c0392b" : s.color, "data-pair-id": pairs[i].pair_id, class: "audit-point" });
          c.append(svg("title", {}, `pair ${pairs[i].pair_id}: ${s.name} ${fmt(y, 3)}`));
          c.addEventListener("click", () => openPair(pairs[i].pair_id));
          chart.append(c);
        });
      }
      let lx = X1 - series.reduce((w, s) => w + 24 + 5.5 * s.name.length, 0);
      for (const s of series) {
        chart.append(svg("line", { x1: lx, x2: lx + 14, y1: top - 7, y2: top - 7, stroke: s.color, "stroke-width": 2 }));
        chart.append(svg("text", { x: lx + 17, y: top - 4 }, s.name));
        lx += 24 + 5.5 * s.name.length;
      }
    };
    const yp = (k) => pairs.map((p) => (p.y_parallax ? p.y_parallax[k] : NaN));
    panel(18, 95, "y-parallax, px (dashed: the limit)", [
      { name: "RMS", values: yp("rms_px"), color: "#2166ac" },
      { name: "median |y|", values: yp("median_abs_px"), color: "#5aae61" }], a.thresholds.max_rms_px);
    const dopAt = (range) => pairs.map((p) => { const d = (p.dop || []).find((x) => x.range_m === range); return d ? d.dop.PDOP : NaN; });
    const ranges = (a.ranges_m || [10, 20]).filter((r) => r === 10 || r === 20);
    panel(140, 95, "PDOP of a point on the axis at, m/px", ranges.map((r, i) => ({ name: `${r} m`, values: dopAt(r), color: i ? "#e66100" : "#7b3294" })));
    chart.append(svg("text", { x: (X0 + X1) / 2, y: 258, "text-anchor": "middle" }, `along the track, m (0 to ${fmt(xmax, 1)}); red: failing pairs`));
    chart.dataset.pairs = String(pairs.length);
  }

  async function auditPair() {
    if (!state.pair) return;
    const out = $("[data-role=result]");
    out.replaceChildren(el("p", { class: "note", text: `auditing pair ${state.pair.id}…` }));
    const r = await getJSON(`/api/v1/audit/pairs/${state.pair.id}`);
    if (!r.ok) { showRefusal(r.body); return; }
    const a = r.body, y = a.y_parallax;
    const rows = [["y-parallax", `median |y| ${fmt(y.median_abs_px, 2)} px, RMS ${fmt(y.rms_px, 2)} px, max ${fmt(y.max_abs_px, 2)} px (${y.tie_points} tie points)`]];
    for (const d of a.dop || []) {
      rows.push([`at ${d.range_m} m`, `PDOP ${fmt(d.dop.PDOP, 3)} m/px, σ ${fmt(d.predicted_sigma_total.total_m, 3)} m (image only ${fmt(d.predicted_sigma_image_only.total_m, 3)} m), angle ${fmt(d.intersection_angle_deg, 2)}°`]);
    }
    if (a.failures && a.failures.length) rows.push(["fails", a.failures.map((x) => (typeof x === "string" ? x : JSON.stringify(x))).join("; ")]);
    out.replaceChildren(el("p", { class: "big", text: `audit of pair ${state.pair.id}` }), table(rows));
  }

  // ---- start -----------------------------------------------------------------------------------------------

  async function start() {
    const params = new URLSearchParams(location.search);
    const pair = params.get("pair");
    const jobs = [drawDrives().catch((err) => setStatus(`could not load the drives: ${err.message}`)), searchPairs(false)];
    if (pair) jobs.push(openPair(pair));
    await Promise.all(jobs);
    document.body.dataset.ready = "true";
  }
  // The page's geometry, for tests and the curious (the console): pure functions, no state.
  window.mri3dPage = Object.freeze({ fundamental, undistortPoint, projectPoint, epipolarCurve, epipolar, ellipseRing,
    heading, offset, utmEpsg });
  start();
})();
