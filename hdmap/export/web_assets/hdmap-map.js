// The hdmap web page: the map's raster tiles, its vector layers by class, the ego path, a
// legend with layer toggles, a scale bar and a feature's properties on click. Its data is
// window.HDMAP_DATA (map-data.js, written by hdmap.export.web): no fetch(), so the page
// works from file://. <body data-hdmap-status> says "loading", "ready" (tiles and vectors
// drawn) or "error" (with data-hdmap-message).
(function () {
  "use strict";
  const body = document.body;
  let failed = false;

  function fail(message) {
    if (failed) return;
    failed = true;
    body.setAttribute("data-hdmap-status", "error");
    body.setAttribute("data-hdmap-message", String(message));
    const box = document.createElement("div");
    box.className = "hdmap-error";
    box.textContent = "hdmap: " + message;
    body.appendChild(box);
  }

  window.addEventListener("error", (e) => fail(e.message || "script error"));
  window.addEventListener("unhandledrejection", (e) => fail((e.reason && e.reason.message) || String(e.reason)));

  if (typeof L === "undefined") {
    fail("the map library (web/leaflet-1.9.4/leaflet.js) did not load");
    return;
  }
  const data = window.HDMAP_DATA;
  if (!data) {
    fail("map-data.js did not load");
    return;
  }
  document.title = data.title;
  const T = data.tiles;

  // A map with no georeference lies in plane city metres: latitude = y, longitude = x.
  // Leaflet's pixel at zoom z is 2^z * (a x + b, c y + d); this puts the map grid (one
  // pixel a cell, origin at the map's top-left corner) at zoom zoom_max, as tiles/ cuts it.
  function localCrs() {
    const k = 1 / (T.resolution_m * Math.pow(2, T.zoom_max));
    const ox = T.origin_city_m[0], oy = T.origin_city_m[1];
    return L.extend({}, L.CRS.Simple, { transformation: new L.Transformation(k, -k * ox, -k, k * oy) });
  }

  const map = L.map("map", {
    crs: data.crs === "local" ? localCrs() : L.CRS.EPSG3857,
    minZoom: T.zoom_min - 4,
    maxZoom: T.zoom_max + 3,
    zoomControl: true,
  });
  map.attributionControl.addAttribution("hdmap");
  map.fitBounds(data.bounds);

  // Tiles that exist: the page asks for no other (a missing file is a console error).
  const present = new Set();
  for (const z of Object.keys(T.present)) {
    for (const x of Object.keys(T.present[z])) {
      for (const y of T.present[z][x]) present.add(z + "/" + x + "/" + y);
    }
  }
  const has = (c) => present.has(c.z + "/" + c.x + "/" + c.y);

  function emptyTile(done) {
    const el = document.createElement("div"); // an <img> with no source would draw a frame
    setTimeout(() => done(null, el), 0);
    return el;
  }

  const FolderTiles = L.TileLayer.extend({
    createTile: function (coords, done) {
      return has(coords) ? L.TileLayer.prototype.createTile.call(this, coords, done) : emptyTile(done);
    },
  });

  // Tiles read from map.pmtiles with HTTP range requests (the vendored pmtiles library).
  const ArchiveTiles = L.GridLayer.extend({
    initialize: function (archive, options) {
      this._archive = archive;
      L.GridLayer.prototype.initialize.call(this, options);
    },
    createTile: function (coords, done) {
      if (!has(coords)) return emptyTile(done);
      const el = document.createElement("img");
      el.alt = "";
      const where = coords.z + "/" + coords.x + "/" + coords.y;
      this._archive.getZxy(coords.z, coords.x, coords.y).then((tile) => {
        if (!tile) throw new Error("tile " + where + " is missing from " + data.pmtiles);
        el.onload = () => {
          URL.revokeObjectURL(el.src);
          done(null, el);
        };
        el.onerror = () => done(new Error("tile " + where + " of " + data.pmtiles + " is not an image"), el);
        el.src = URL.createObjectURL(new Blob([tile.data], { type: "image/png" }));
      }).catch((err) => done(err, el));
      return el;
    },
  });

  const tileOptions = {
    tileSize: T.tile_px,
    minNativeZoom: T.zoom_min,
    maxNativeZoom: T.zoom_max,
    minZoom: T.zoom_min - 4,
    maxZoom: T.zoom_max + 3,
    bounds: data.bounds,
    noWrap: true,
    className: "hdmap-tiles",
  };

  // The vector layers, one per class, on one canvas (a click finds lines within 6 px).
  const renderer = L.canvas({ tolerance: 6, padding: 0.5 });
  const colors = {};
  for (const layer of data.layers) colors[layer.name] = layer.color;

  function styleFor(feature) {
    const p = feature.properties;
    const color = colors[p.class] || "#a0a0a0";
    if (p.class === "ped_crossing") return { color: color, weight: 2, fillColor: color, fillOpacity: 0.3 };
    if (p.class === "lane_centerline") return { color: color, weight: 2, dashArray: "3 6" };
    if (p.class === "trajectory") return { color: color, weight: 3, opacity: 0.9 };
    const style = p.style || "";
    const s = { color: color, weight: style.indexOf("double") >= 0 ? 7 : 3, opacity: 1, lineCap: "butt" };
    if (style.indexOf("dashed") >= 0) s.dashArray = "10 8";
    return s;
  }

  function escapeHtml(text) {
    return String(text).replace(/[&<>"']/g, (c) => "&#" + c.charCodeAt(0) + ";");
  }

  function propertiesTable(feature) {
    const shown = (v) => (v !== null && typeof v === "object" ? JSON.stringify(v) : v);
    const rows = Object.keys(feature.properties).map((k) =>
      "<tr><td>" + escapeHtml(k) + "</td><td>" + escapeHtml(shown(feature.properties[k])) + "</td></tr>");
    return '<table class="hdmap-props">' + rows.join("") + "</table>";
  }

  const layers = {};
  for (const layer of data.layers) {
    layers[layer.name] = L.geoJSON(null, {
      renderer: renderer,
      style: styleFor,
      onEachFeature: (feature, leafletLayer) => leafletLayer.bindPopup(() => propertiesTable(feature)),
    });
  }
  // Double lines: a gap in the background colour down the middle of the wide stroke.
  const gaps = L.geoJSON(null, {
    renderer: renderer,
    interactive: false,
    style: () => ({ color: data.background, weight: 2, opacity: 1, lineCap: "butt" }),
  });
  for (const feature of data.features.features) {
    const group = layers[feature.properties.class];
    if (!group) continue;
    group.addData(feature);
    if ((feature.properties.style || "").indexOf("double") >= 0) gaps.addData(feature);
  }
  const doubleOf = {};
  for (const name of Object.keys(layers)) {
    doubleOf[name] = L.layerGroup();
  }
  gaps.eachLayer((l) => doubleOf[l.feature.properties.class].addLayer(l));

  let tileLayer = null;
  let source = "tiles";

  function showLayer(name, on) {
    const group = name === "tiles" ? tileLayer : layers[name];
    if (!group) return;
    if (on) {
      group.addTo(map);
      if (doubleOf[name]) doubleOf[name].addTo(map);
    } else {
      map.removeLayer(group);
      if (doubleOf[name]) map.removeLayer(doubleOf[name]);
    }
  }

  function legendControl(note) {
    const control = L.control({ position: "topright" });
    control.onAdd = function () {
      const panel = L.DomUtil.create("div", "hdmap-panel");
      L.DomEvent.disableClickPropagation(panel);
      L.DomEvent.disableScrollPropagation(panel);
      const h1 = L.DomUtil.create("h1", "", panel);
      h1.textContent = data.title;
      const toggle = (name, text, sample) => {
        const label = L.DomUtil.create("label", "", panel);
        const box = L.DomUtil.create("input", "", label);
        box.type = "checkbox";
        box.checked = true;
        box.setAttribute("data-layer", name);
        box.addEventListener("change", () => showLayer(name, box.checked));
        if (sample) label.appendChild(sample);
        label.appendChild(document.createTextNode(text));
      };
      L.DomUtil.create("h2", "", panel).textContent = "Raster map";
      toggle("tiles", "map tiles (" + source + ")", null);
      for (const entry of data.raster_legend) {
        const row = L.DomUtil.create("div", "row", panel);
        const swatch = L.DomUtil.create("span", "hdmap-swatch", row);
        swatch.style.background = entry.color;
        row.appendChild(document.createTextNode(entry.name));
      }
      if (data.layers.length) L.DomUtil.create("h2", "", panel).textContent = "Vector layers";
      for (const layer of data.layers) {
        const sample = document.createElement("span");
        sample.className = layer.name === "ped_crossing" ? "hdmap-swatch" : "hdmap-line";
        sample.style.borderColor = layer.color;
        if (layer.name === "ped_crossing") sample.style.background = layer.color;
        if (layer.name === "lane_centerline") sample.className += " dashed";
        toggle(layer.name, layer.name + " (" + layers[layer.name].getLayers().length + ")",
          sample);
      }
      const foot = L.DomUtil.create("div", "hdmap-note", panel);
      foot.textContent = (data.crs === "local" ? "plane city metres (no georeference)" : "WGS84, web mercator") +
        (note ? "; " + note : "") + "; click a line for its properties";
      return panel;
    };
    return control;
  }

  function start(layer, note) {
    tileLayer = layer;
    body.setAttribute("data-hdmap-source", source);
    legendControl(note).addTo(map);
    L.control.scale({ imperial: false, maxWidth: 160 }).addTo(map);
    let ready = false;
    layer.on("tileerror", (e) => {
      const c = e.coords;
      fail("tile " + c.z + "/" + c.x + "/" + c.y + " did not load" + (e.error ? ": " + e.error.message : ""));
    });
    layer.on("load", () => {
      if (ready || failed) return;
      ready = true;
      // The canvas draws the vectors on the next animation frame; one more, and they are on screen.
      requestAnimationFrame(() => requestAnimationFrame(() => {
        if (!failed) body.setAttribute("data-hdmap-status", "ready");
      }));
    });
    layer.addTo(map);
    for (const name of Object.keys(layers)) showLayer(name, true);
    window.hdmap = { map: map, tiles: layer, layers: layers, source: source, showLayer: showLayer };
  }

  const wantArchive = new URLSearchParams(location.search).get("source") === "pmtiles";
  if (!wantArchive) {
    start(new FolderTiles(T.url, tileOptions), "");
  } else if (!data.pmtiles) {
    start(new FolderTiles(T.url, tileOptions), "this map has no PMTiles archive (--formats pmtiles)");
  } else if (!/^https?:$/.test(location.protocol)) {
    start(new FolderTiles(T.url, tileOptions), data.pmtiles + " needs the page served over HTTP (hdmap serve)");
  } else {
    const archive = new pmtiles.PMTiles(data.pmtiles);
    archive.getHeader().then((header) => {
      if (header.tileType !== pmtiles.TileType.Png) throw new Error(data.pmtiles + " does not hold PNG tiles");
      source = "pmtiles";
      start(new ArchiveTiles(archive, tileOptions), "");
    }).catch((err) => {
      start(new FolderTiles(T.url, tileOptions), data.pmtiles + " could not be read (" + err.message + ")");
    });
  }
})();
