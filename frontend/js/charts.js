// Small SVG charts for the dashboard: a line chart (the solver's convergence) and grouped bars
// (per-pose errors, as the seed's Fig. 6). Hand-written rather than a charting library: the page
// has no build step and must work in an operating room without internet.

const NS = "http://www.w3.org/2000/svg";
const MARGIN = { left: 64, right: 12, top: 12, bottom: 40 };

function node(name, attrs = {}, parent = null, text = null) {
  const e = document.createElementNS(NS, name);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text !== null) e.textContent = text;
  if (parent) parent.appendChild(e);
  return e;
}

function fmt(v) {
  if (v === 0) return "0";
  const a = Math.abs(v);
  if (a >= 1e4 || a < 1e-3) return v.toExponential(0);
  if (a >= 100) return v.toFixed(0);
  if (a >= 1) return v.toPrecision(3).replace(/\.?0+$/, "");
  return v.toPrecision(2);
}

// A y scale: linear over [0, max] or logarithmic over whole decades around the data.
function yScale(values, log, height) {
  const finite = values.filter((v) => Number.isFinite(v) && (!log || v > 0));
  if (!finite.length) return null;
  if (log) {
    const lo = Math.floor(Math.log10(Math.min(...finite)));
    let hi = Math.ceil(Math.log10(Math.max(...finite)));
    if (hi === lo) hi = lo + 1;
    const y = (v) => height - ((Math.log10(Math.max(v, 10 ** lo)) - lo) / (hi - lo)) * height;
    const ticks = [];
    const step = Math.max(1, Math.ceil((hi - lo) / 6));
    for (let d = lo; d <= hi; d += step) ticks.push(10 ** d);
    return { y, ticks };
  }
  const hi = Math.max(...finite, 0) || 1;
  const y = (v) => height - (v / hi) * height;
  const ticks = [0, 0.25, 0.5, 0.75, 1].map((f) => f * hi);
  return { y, ticks };
}

function frame(svg, opts) {
  svg.replaceChildren();
  const W = svg.clientWidth || Number(svg.getAttribute("width")) || 560;
  const H = svg.clientHeight || Number(svg.getAttribute("height")) || 220;
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  const w = W - MARGIN.left - MARGIN.right;
  const h = H - MARGIN.top - MARGIN.bottom;
  const g = node("g", { transform: `translate(${MARGIN.left},${MARGIN.top})` }, svg);
  if (opts.xLabel) node("text", { x: w / 2, y: h + 34, "text-anchor": "middle", class: "axis-label" }, g, opts.xLabel);
  if (opts.yLabel)
    node(
      "text",
      { x: -h / 2, y: -50, transform: "rotate(-90)", "text-anchor": "middle", class: "axis-label" },
      g,
      opts.yLabel,
    );
  return { g, w, h };
}

function yAxis(g, scale, w) {
  for (const t of scale.ticks) {
    const y = scale.y(t);
    node("line", { x1: 0, x2: w, y1: y, y2: y, class: "grid" }, g);
    node("text", { x: -6, y: y + 4, "text-anchor": "end", class: "tick" }, g, fmt(t));
  }
}

// series: [{name, color, points: [[x, y], ...]}]; opts: {logY, xLabel, yLabel, integerX, empty,
// dots (default true: a circle with its value per point; false for long series, e.g. a trace)}
export function lineChart(svg, series, opts = {}) {
  const { g, w, h } = frame(svg, opts);
  const pts = series.flatMap((s) => s.points);
  if (!pts.length) {
    node("text", { x: w / 2, y: h / 2, "text-anchor": "middle", class: "empty" }, g, opts.empty || "no data yet");
    return;
  }
  const xs = pts.map((p) => p[0]);
  let x0 = Math.min(...xs);
  let x1 = Math.max(...xs);
  if (x1 === x0) x1 = x0 + 1;
  const x = (v) => ((v - x0) / (x1 - x0)) * w;
  const scale = yScale(
    pts.map((p) => p[1]),
    opts.logY,
    h,
  );
  if (!scale) return;
  yAxis(g, scale, w);
  const xticks = opts.integerX ? [...new Set(xs)].sort((a, b) => a - b) : [x0, (x0 + x1) / 2, x1];
  const every = Math.max(1, Math.ceil(xticks.length / 12));
  xticks.forEach((t, i) => {
    if (i % every === 0) node("text", { x: x(t), y: h + 16, "text-anchor": "middle", class: "tick" }, g, fmt(t));
  });
  for (const s of series) {
    const d = s.points.map((p, i) => `${i ? "L" : "M"}${x(p[0]).toFixed(1)},${scale.y(p[1]).toFixed(1)}`).join("");
    node("path", { d, fill: "none", stroke: s.color, "stroke-width": 2, class: "series" }, g);
    if (opts.dots === false) continue;
    for (const p of s.points) {
      const c = node("circle", { cx: x(p[0]), cy: scale.y(p[1]), r: 3.5, fill: s.color, class: "point" }, g);
      c.dataset.x = p[0];
      c.dataset.y = p[1];
      node("title", {}, c, `${s.name}: ${fmt(p[0])}, ${p[1].toPrecision(6)}`);
    }
  }
  legend(g, series, w);
}

// categories: labels; series: [{name, color, values: [...]}] (one value per category)
export function barChart(svg, categories, series, opts = {}) {
  const { g, w, h } = frame(svg, opts);
  if (!categories.length) {
    node("text", { x: w / 2, y: h / 2, "text-anchor": "middle", class: "empty" }, g, opts.empty || "no data yet");
    return;
  }
  const scale = yScale(
    series.flatMap((s) => s.values),
    opts.logY,
    h,
  );
  if (!scale) return;
  yAxis(g, scale, w);
  const band = w / categories.length;
  const bw = Math.max(1, (band * 0.8) / series.length);
  const every = Math.max(1, Math.ceil(categories.length / 20));
  categories.forEach((c, i) => {
    if (i % every === 0)
      node("text", { x: (i + 0.5) * band, y: h + 16, "text-anchor": "middle", class: "tick" }, g, String(c));
    series.forEach((s, k) => {
      const v = s.values[i];
      if (!Number.isFinite(v)) return;
      const y = scale.y(opts.logY ? Math.max(v, 1e-300) : v);
      const r = node(
        "rect",
        { x: i * band + band * 0.1 + k * bw, y, width: bw, height: Math.max(h - y, 0.5), fill: s.color, class: "bar" },
        g,
      );
      r.dataset.value = v;
      node("title", {}, r, `pose ${c}, ${s.name}: ${v.toPrecision(4)}`);
    });
  });
  legend(g, series, w);
}

function legend(g, series, w) {
  series.forEach((s, i) => {
    const y = 4 + i * 16;
    node("rect", { x: w - 150, y, width: 10, height: 10, fill: s.color }, g);
    node("text", { x: w - 134, y: y + 9, class: "legend" }, g, s.name);
  });
}
