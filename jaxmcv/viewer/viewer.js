/* jaxmcv compare viewer. The data format and the URL options are described in
   jaxmcv/viewer/__init__.py. No network, no libraries: the page is one file. */
(function () {
  'use strict';
  const errors = [];
  window.addEventListener('error', (e) => errors.push(String(e.message || e)));
  window.addEventListener('unhandledrejection', (e) => errors.push('unhandled rejection: ' + e.reason));

  const DATA = JSON.parse(document.getElementById('jaxmcv-data').textContent);
  const params = new URLSearchParams(location.search);
  const MIRROR = params.has('mirror') && params.get('mirror') !== '0';
  const W = DATA.width, H = DATA.height;
  const MODES = [['image', 'image'], ['relerr', 'rel. error'], ['logerr', 'log error'], ['cvs', 'CVs']];
  // the map the worst pixels are marked on
  const OUTLIER_MODE = 'logerr';
  const $ = (id) => document.getElementById(id);

  // float16 (as written by numpy '<f2') to float32, by table
  const HALF = new Float32Array(65536);
  for (let h = 0; h < 65536; h++) {
    const s = h & 0x8000 ? -1 : 1, e = (h >> 10) & 0x1f, m = h & 0x3ff;
    HALF[h] = e === 0 ? s * m * Math.pow(2, -24)
      : e === 31 ? (m ? NaN : s * Infinity) : s * (1 + m / 1024) * Math.pow(2, e - 15);
  }
  function decode(img) {
    const bin = atob(img.data), bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    const u16 = new Uint16Array(bytes.buffer), out = new Float32Array(u16.length);
    const k = Math.pow(2, img.scale_log2);
    for (let i = 0; i < u16.length; i++) out[i] = HALF[u16[i]] * k;
    return out;
  }
  function lazy(img) {
    let v = null;
    return () => (v = v || decode(img));
  }
  // jaxmcv.io.write_png: scale, clip to [0, 1], sRGB-encode, 8 bits; NaN and -inf black, +inf white
  function srgb8(x) {
    if (!(x > 0)) return 0;
    if (x >= 1) return 255;
    return Math.round((x <= 0.0031308 ? 12.92 * x : 1.055 * Math.pow(x, 1 / 2.4) - 0.055) * 255);
  }
  const pct = (x) => (x === null || x === undefined || !Number.isFinite(x) ? '-' : (100 * x).toFixed(1) + '%');
  const fmt = (x) => (Number.isFinite(x) ? (Math.abs(x) >= 1e4 || (x !== 0 && Math.abs(x) < 1e-3)
    ? x.toExponential(2) : x.toPrecision(3)) : String(x));

  let exposure = 0, fit = 1, vw = 1, vh = 1, drag = null;
  const view = { z: 1, cx: W / 2, cy: H / 2 };

  // ------------------------------------------------------------------ panels
  const ref = DATA.panels[0];
  const panels = DATA.panels.map((d, i) => {
    const src = MIRROR ? ref : d;
    const p = {
      label: d.label, index: i, mode: 'image', drawn: false, mapsDrawn: new Set(),
      pixels: lazy(src.image), channels: src.image.c, maps: {},
    };
    if (!MIRROR) {
      for (const [name, m] of Object.entries(d.maps)) {
        p.maps[name] = { values: lazy(m.data), lut: DATA.luts[m.cmap], vmin: m.vmin, vmax: m.vmax,
                         title: m.title, cmap: m.cmap, log10: !!m.log10 };
      }
    }
    p.outliers = !MIRROR && d.outliers && d.outliers.pixels.length ? d.outliers : null;
    const fig = document.createElement('figure');
    fig.className = 'panel';
    const cap = document.createElement('figcaption');
    const label = document.createElement('span');
    label.className = 'label';
    label.textContent = d.label + (MIRROR && i > 0 ? ' (showing the reference)' : '');
    const modes = document.createElement('span');
    modes.className = 'modes';
    p.buttons = {};
    for (const [mode, text] of MODES) {
      const b = document.createElement('button');
      b.type = 'button';
      b.textContent = text;
      b.disabled = mode !== 'image' && !p.maps[mode];
      b.addEventListener('click', () => setMode(p, mode));
      modes.appendChild(b);
      p.buttons[mode] = b;
    }
    const info = document.createElement('div');
    info.className = 'info';
    info.textContent = d.info;
    info.title = d.info;
    p.legend = document.createElement('div');
    p.legend.className = 'legend';
    p.value = document.createElement('div');
    p.value.className = 'value';
    cap.append(label, modes, info, p.legend, p.value);
    const vp = document.createElement('div');
    vp.className = 'viewport';
    const canvas = document.createElement('canvas');
    canvas.width = W;
    canvas.height = H;
    canvas.style.width = W + 'px';
    canvas.style.height = H + 'px';
    vp.appendChild(canvas);
    p.markers = [];
    p.entries = [];
    if (p.outliers) {
      // the worst pixels: listed with their coordinates and share, marked on the log-error map
      const list = document.createElement('div');
      list.className = 'outliers';
      const o = p.outliers, k = o.count;
      const head = document.createElement('span');
      head.textContent = `worst ${k} (0.1%): ${pct(o.worst_share)} of relMSE; worst pixels:`;
      list.appendChild(head);
      o.pixels.forEach((q, j) => {
        const b = document.createElement('button');
        b.type = 'button';
        b.className = 'outlier' + (j < k ? ' worst' : '');
        b.textContent = `(${q.x}, ${q.y}) ${pct(q.share)}`;
        b.title = `pixel (${q.x}, ${q.y}): relative squared error ${fmt(q.error)}, ${pct(q.share)} of the image's ` +
          `relMSE${j < k ? ' (in the worst 0.1%)' : ''}; click to centre on it`;
        b.addEventListener('click', () => focus(p, q));
        list.appendChild(b);
        p.entries.push(b);
        const mk = document.createElement('div');
        mk.className = 'marker' + (j < k ? ' worst' : '');
        mk.title = b.title;
        mk.dataset.x = q.x;
        mk.dataset.y = q.y;
        vp.appendChild(mk);
        p.markers.push(mk);
      });
      p.list = list;
    }
    fig.append(cap, vp);
    if (p.list) fig.appendChild(p.list);  // below the viewport, so that the viewports line up
    $('panels').appendChild(fig);
    Object.assign(p, { figure: fig, viewport: vp, canvas: canvas, ctx: canvas.getContext('2d') });
    bind(p);
    return p;
  });

  function draw(p) {
    const img = p.ctx.createImageData(W, H), d = img.data, n = W * H;
    if (p.mode === 'image') {
      const v = p.pixels(), c = p.channels, k = Math.pow(2, exposure);
      for (let i = 0, j = 0; i < n; i++, j += 4) {
        const o = i * c;
        d[j] = srgb8(v[o] * k);
        d[j + 1] = srgb8(v[o + (c > 1 ? 1 : 0)] * k);
        d[j + 2] = srgb8(v[o + (c > 2 ? 2 : 0)] * k);
        d[j + 3] = 255;
      }
      p.legend.textContent = `image, ${exposure >= 0 ? '+' : ''}${exposure.toFixed(1)} EV`;
    } else {
      // jaxmcv.io.write_colormap_png: linear from [vmin, vmax], matplotlib's index floor(t * 256)
      const m = p.maps[p.mode], v = m.values(), lut = m.lut, span = m.vmax - m.vmin;
      for (let i = 0, j = 0; i < n; i++, j += 4) {
        const x = v[i];
        if (Number.isFinite(x)) {
          const t = span > 0 ? Math.min(1, Math.max(0, (x - m.vmin) / span)) : 0;
          const q = 3 * Math.min(255, Math.floor(t * 256));
          d[j] = lut[q]; d[j + 1] = lut[q + 1]; d[j + 2] = lut[q + 2];
        } else {
          d[j] = d[j + 1] = d[j + 2] = 0;
        }
        d[j + 3] = 255;
      }
      p.legend.textContent = m.log10
        ? `${m.title}: ${fmt(Math.pow(10, m.vmin))} – ${fmt(Math.pow(10, m.vmax))}, log scale (${m.cmap}; ` +
          'black: not finite; squares: worst pixels)'
        : `${m.title}: ${fmt(m.vmin)} – ${fmt(m.vmax)} (${m.cmap}; black: not finite)`;
      p.mapsDrawn.add(p.mode);
    }
    p.ctx.putImageData(img, 0, 0);
    p.drawn = true;
  }

  function setMode(p, mode) {
    if (mode !== 'image' && !p.maps[mode]) mode = 'image';
    p.mode = mode;
    for (const [m, b] of Object.entries(p.buttons)) b.classList.toggle('active', m === mode);
    for (const mk of p.markers) mk.hidden = mode !== OUTLIER_MODE;
    draw(p);
  }
  // centre the shared view on a listed pixel, zoomed in, its panel on the log-error map
  function focus(p, q) {
    if (p.maps[OUTLIER_MODE]) setMode(p, OUTLIER_MODE);
    view.z = Math.max(view.z, Math.min(64, Math.max(W, H) / 8));
    view.cx = q.x + 0.5;
    view.cy = q.y + 0.5;
    apply();
  }

  // ------------------------------------------------------------------ the shared view
  function transformOf() {
    const s = fit * view.z;
    return { s: +s.toFixed(5), tx: +(vw / 2 - view.cx * s).toFixed(3), ty: +(vh / 2 - view.cy * s).toFixed(3) };
  }
  function apply() {
    const t = transformOf(), css = `translate(${t.tx}px, ${t.ty}px) scale(${t.s})`;
    for (const p of panels) {
      p.canvas.style.transform = css;
      p.canvas.classList.toggle('smooth', t.s < 1);
      for (const mk of p.markers) {  // a square around the pixel, at least 9 CSS pixels wide
        const side = Math.max(9, t.s + 4), x = +mk.dataset.x, y = +mk.dataset.y;
        mk.style.width = mk.style.height = side + 'px';
        mk.style.left = (t.tx + (x + 0.5) * t.s - side / 2) + 'px';
        mk.style.top = (t.ty + (y + 0.5) * t.s - side / 2) + 'px';
      }
    }
    $('zoom-out').textContent = `zoom ${view.z.toFixed(2)}x (${t.s.toFixed(2)} screen px per pixel)`;
  }
  function zoomAt(px, py, f) {
    const t = transformOf();
    const ix = (px - t.tx) / t.s, iy = (py - t.ty) / t.s;
    view.z = Math.min(4096, Math.max(0.05, view.z * f));
    const s = fit * view.z;
    view.cx = ix - (px - vw / 2) / s;
    view.cy = iy - (py - vh / 2) / s;
    apply();
  }
  function reset() {
    Object.assign(view, { z: 1, cx: W / 2, cy: H / 2 });
    apply();
  }
  function local(vp, ev) {
    const r = vp.getBoundingClientRect();
    return [ev.clientX - r.left - vp.clientLeft, ev.clientY - r.top - vp.clientTop];
  }
  function bind(p) {
    const vp = p.viewport;
    vp.addEventListener('wheel', (ev) => {
      ev.preventDefault();
      const unit = ev.deltaMode === 1 ? 16 : ev.deltaMode === 2 ? vh : 1;
      const [x, y] = local(vp, ev);
      zoomAt(x, y, Math.exp(-ev.deltaY * unit * 0.002));
    }, { passive: false });
    vp.addEventListener('mousedown', (ev) => {
      if (ev.button !== 0) return;
      drag = { x: ev.clientX, y: ev.clientY };
      vp.classList.add('dragging');
      ev.preventDefault();
    });
    vp.addEventListener('dblclick', reset);
    vp.addEventListener('mousemove', (ev) => { if (!drag) hover(...local(vp, ev)); });
    vp.addEventListener('mouseleave', () => { for (const q of panels) q.value.textContent = ''; });
  }
  window.addEventListener('mousemove', (ev) => {
    if (!drag) return;
    const s = fit * view.z;
    view.cx -= (ev.clientX - drag.x) / s;
    view.cy -= (ev.clientY - drag.y) / s;
    drag = { x: ev.clientX, y: ev.clientY };
    apply();
  });
  window.addEventListener('mouseup', () => {
    drag = null;
    for (const p of panels) p.viewport.classList.remove('dragging');
  });
  function hover(x, y) {
    const t = transformOf(), ix = Math.floor((x - t.tx) / t.s), iy = Math.floor((y - t.ty) / t.s);
    const inside = ix >= 0 && iy >= 0 && ix < W && iy < H;
    $('hover').textContent = inside ? `pixel (${ix}, ${iy})` : 'outside the image';
    for (const p of panels) {
      if (!inside) { p.value.textContent = ''; continue; }
      const i = iy * W + ix;
      if (p.mode === 'image') {
        const v = p.pixels(), c = p.channels, o = i * c;
        p.value.textContent = 'rgb ' + [0, 1, 2].map((k) => fmt(v[o + Math.min(k, c - 1)])).join(' ');
      } else {
        const m = p.maps[p.mode], x = m.values()[i];
        p.value.textContent = m.log10 ? `${m.title} ${fmt(Math.pow(10, x))} (log10 ${fmt(x)})`
          : `${m.title} ${fmt(x)}`;
      }
    }
  }

  function layout() {
    const n = panels.length, gap = 8, avail = Math.max(200, document.documentElement.clientWidth - 16);
    const cols = Math.max(1, Math.min(n, Math.floor((avail + gap) / (240 + gap))));
    let w = Math.floor((avail - gap * (cols - 1)) / cols) - 2;
    let h = Math.round(w * H / W);
    const maxH = Math.max(120, Math.floor(window.innerHeight * 0.72));
    if (h > maxH) { h = maxH; w = Math.round(h * W / H); }
    vw = w; vh = h;
    for (const p of panels) {
      p.viewport.style.width = (w + 2) + 'px';
      p.viewport.style.height = (h + 2) + 'px';
      p.figure.style.width = (w + 2) + 'px';
    }
    fit = Math.min(w / W, h / H);
    apply();
  }

  // ------------------------------------------------------------------ controls, results
  $('ev').addEventListener('input', (ev) => {
    exposure = +ev.target.value;
    $('ev-out').textContent = `${exposure >= 0 ? '+' : ''}${exposure.toFixed(1)} EV`;
    for (const p of panels) if (p.mode === 'image') draw(p);
  });
  for (const b of document.querySelectorAll('.global-mode')) {
    b.disabled = b.dataset.mode !== 'image' && !panels.some((p) => p.maps[b.dataset.mode]);
    b.addEventListener('click', () => { for (const p of panels) setMode(p, b.dataset.mode); });
  }
  $('reset').addEventListener('click', reset);
  window.addEventListener('resize', layout);
  $('notes').textContent = DATA.notes;
  $('table').textContent = DATA.table;
  for (const plot of DATA.plots) {
    const fig = document.createElement('figure'), img = document.createElement('img');
    img.src = plot.src;
    img.alt = plot.title;
    fig.appendChild(img);
    $('plots').appendChild(fig);
  }
  const hash = /#view=([-0-9.e]+),([-0-9.e]+),([-0-9.e]+)/.exec(location.hash);
  if (hash) Object.assign(view, { z: +hash[1], cx: +hash[2], cy: +hash[3] });
  layout();
  for (const p of panels) setMode(p, params.get('mode') || 'image');

  // ------------------------------------------------------------------ self-test (?selftest=1)
  function selftest() {
    const out = $('selftest'), fails = [];
    let loaded = 0, maps = 0, outliers = 0;
    try {
      const first = panels[0].viewport, r = first.getBoundingClientRect(), z0 = view.z;
      first.dispatchEvent(new WheelEvent('wheel', {
        deltaY: -500, deltaMode: 0, bubbles: true, cancelable: true,
        clientX: r.left + first.clientLeft + 0.3 * vw, clientY: r.top + first.clientTop + 0.6 * vh }));
      if (!(view.z > 2 * z0)) fails.push(`the wheel on panel 1 did not zoom (zoom ${view.z})`);
      const last = panels[panels.length - 1].viewport, r2 = last.getBoundingClientRect();
      const x0 = r2.left + r2.width / 2, y0 = r2.top + r2.height / 2, c0 = [view.cx, view.cy];
      last.dispatchEvent(new MouseEvent('mousedown', { clientX: x0, clientY: y0, button: 0, bubbles: true,
                                                       cancelable: true }));
      window.dispatchEvent(new MouseEvent('mousemove', { clientX: x0 + 15, clientY: y0 + 9, bubbles: true }));
      window.dispatchEvent(new MouseEvent('mouseup', { clientX: x0 + 15, clientY: y0 + 9, bubbles: true }));
      if (!(view.cx < c0[0] && view.cy < c0[1])) fails.push('the drag on the last panel did not pan');
      for (const p of panels) for (const b of Object.values(p.buttons)) if (!b.disabled) b.click();
      for (const p of panels) p.buttons.image.click();
      const ev = $('ev');
      for (const v of ['2', '0']) { ev.value = v; ev.dispatchEvent(new Event('input', { bubbles: true })); }
      loaded = panels.filter((p) => p.drawn).length;
      maps = panels.reduce((a, p) => a + p.mapsDrawn.size, 0);
      const expected = panels.reduce((a, p) => a + Object.keys(p.maps).length, 0);
      if (loaded !== panels.length) fails.push(`${loaded} of ${panels.length} images drawn`);
      if (maps !== expected) fails.push(`${maps} of ${expected} maps drawn`);
      const ts = panels.map((p) => getComputedStyle(p.canvas).transform);
      if (new Set(ts).size !== 1) fails.push('transforms differ: ' + ts.join(' | '));
      const sizes = panels.map((p) => p.viewport.clientWidth + 'x' + p.viewport.clientHeight);
      if (new Set(sizes).size !== 1) fails.push('viewports differ in size: ' + sizes.join(', '));
      for (const p of panels) {
        const px = p.ctx.getImageData(0, 0, W, H).data;
        for (let j = 3; j < px.length; j += 4) {
          if (px[j] !== 255) { fails.push(`${p.label}: its canvas is not fully drawn`); break; }
        }
      }
      outliers = selftestOutliers(fails);
    } catch (e) {
      fails.push('exception: ' + (e && e.message));
    }
    for (const e of errors) fails.push('script error: ' + e);
    const t = transformOf();
    out.dataset.view = JSON.stringify({
      zoom: view.z, cx: view.cx, cy: view.cy, s: t.s, tx: t.tx, ty: t.ty, width: W, height: H, mirror: MIRROR,
      viewports: panels.map((p) => {
        const r = p.viewport.getBoundingClientRect();
        return { label: p.label, left: r.left + p.viewport.clientLeft, top: r.top + p.viewport.clientTop,
                 width: p.viewport.clientWidth, height: p.viewport.clientHeight };
      }),
    });
    out.textContent = fails.length ? 'selftest: FAIL: ' + fails.join('; ')
      : `selftest: ok, ${loaded} images loaded, ${maps} maps drawn, transforms in sync ` +
        `(zoom ${view.z.toFixed(3)}x, ${panels.length} panels), ${outliers} outliers marked`;
    out.hidden = false;
  }
  // the worst pixels: every listed one has its square; a click on the last listing panel's worst
  // centres the view on it, shows its log-error map with the square on that pixel, and that pixel
  // holds the map's largest value. Returns the number of squares.
  function selftestOutliers(fails) {
    let marked = 0;
    for (const p of panels) {
      if (!p.outliers) continue;
      if (p.markers.length !== p.outliers.pixels.length || p.entries.length !== p.markers.length) {
        fails.push(`${p.label}: ${p.markers.length} squares for ${p.outliers.pixels.length} listed pixels`);
      }
      marked += p.markers.length;
    }
    const p = panels.filter((q) => q.outliers && q.maps[OUTLIER_MODE]).pop();
    if (!p) return marked;
    const q = p.outliers.pixels[0];
    p.entries[0].click();
    if (p.mode !== OUTLIER_MODE || p.markers[0].hidden) fails.push(`${p.label}: the click did not show its map`);
    if (Math.abs(view.cx - (q.x + 0.5)) > 1e-6 || Math.abs(view.cy - (q.y + 0.5)) > 1e-6) {
      fails.push(`${p.label}: the click on (${q.x}, ${q.y}) centred the view on (${view.cx}, ${view.cy})`);
    }
    const vr = p.viewport.getBoundingClientRect(), mr = p.markers[0].getBoundingClientRect();
    const mx = mr.left + mr.width / 2 - vr.left - p.viewport.clientLeft;
    const my = mr.top + mr.height / 2 - vr.top - p.viewport.clientTop;
    if (Math.abs(mx - vw / 2) > 1 || Math.abs(my - vh / 2) > 1) {
      fails.push(`${p.label}: the worst pixel's square is at (${mx}, ${my}), the view's centre (${vw / 2}, ${vh / 2})`);
    }
    const v = p.maps[OUTLIER_MODE].values(), top = v[q.y * W + q.x];
    let hi = -Infinity;
    for (let i = 0; i < v.length; i++) if (Number.isFinite(v[i]) && v[i] > hi) hi = v[i];
    if (Number.isFinite(top) && top < hi - 1e-3 * Math.max(1, Math.abs(hi))) {
      fails.push(`${p.label}: the worst pixel listed (${q.x}, ${q.y}) has ${top} on its map, whose largest is ${hi}`);
    }
    hover(mx, my);
    if ($('hover').textContent !== `pixel (${q.x}, ${q.y})`) {
      fails.push(`hovering the square shows ${$('hover').textContent}, not pixel (${q.x}, ${q.y})`);
    }
    p.buttons.image.click();
    if (!p.markers[0].hidden) fails.push(`${p.label}: squares still shown on the image`);
    return marked;
  }
  if (params.has('selftest') && params.get('selftest') !== '0') {
    window.addEventListener('load', () => setTimeout(selftest, 0));
  }
})();
