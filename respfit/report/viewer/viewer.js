/* respfit's 3D view of a fit: the organ surfaces in the reference and each fitted state,
   rotate (drag), zoom (wheel), switch organ and state, play the breathing, colour by error.
   Reads window.RESPFIT_VIEW (view-data.js, written by respfit show) and window.THREE
   (vendor/three.min.js). Works from file://: classic scripts only, no network.

   Frames: meshes are stored in world LPS mm; the scene turns them so that +Y is superior
   and +Z anterior (x, y, z) -> (x, z, -y), the patient seen from the front. */
(function () {
  "use strict";
  var data = window.RESPFIT_VIEW;
  var api = { ready: false, errors: [] };
  window.respfitViewer = api;

  function fail(message) {
    api.errors.push(message);
    var box = document.getElementById("view-message");
    if (box) { box.textContent = message; box.hidden = false; }
  }

  function decode(b64, Type) {
    var bin = atob(b64), bytes = new Uint8Array(bin.length);
    for (var i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    return new Type(bytes.buffer);
  }

  // blue (0) -> cyan -> green -> yellow -> red (vmax): the error maps' colours; grey: left out
  function errorColour(d, vmax, out, k) {
    if (!isFinite(d)) { out[k] = out[k + 1] = out[k + 2] = toLinear(0.5); return; }
    var t = vmax > 0 ? Math.min(Math.max(d / vmax, 0), 1) : 0;
    var h = (1 - t) * 4, i = Math.min(Math.floor(h), 4), f = h - i, r, g, b;
    if (i === 0) { r = 1; g = f; b = 0; } else if (i === 1) { r = 1 - f; g = 1; b = 0; }
    else if (i === 2) { r = 0; g = 1; b = f; } else if (i === 3) { r = 0; g = 1 - f; b = 1; }
    else { r = 0; g = 0; b = 1; }
    out[k] = toLinear(r); out[k + 1] = toLinear(g); out[k + 2] = toLinear(b);
  }

  // three.js takes vertex colours as linear RGB
  function toLinear(c) { return c <= 0.04045 ? c / 12.92 : Math.pow((c + 0.055) / 1.055, 2.4); }

  function start() {
    if (!data) { fail("view-data.js is missing: run respfit show again"); return; }
    if (!window.THREE) { fail("vendor/three.min.js is missing: run respfit show again"); return; }
    var THREE = window.THREE;
    var host = document.getElementById("view");
    var renderer;
    try {
      renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    } catch (e) {
      fail("this browser cannot draw WebGL, so the 3D view is off (" + e.message + ")");
      return;
    }
    renderer.setPixelRatio(window.devicePixelRatio || 1);
    var width = host.clientWidth || 800, height = host.clientHeight || 520;
    renderer.setSize(width, height);
    host.appendChild(renderer.domElement);
    var scene = new THREE.Scene();
    scene.background = new THREE.Color(0xf4f4f4);
    scene.add(new THREE.AmbientLight(0xffffff, 0.9));
    var camera = new THREE.PerspectiveCamera(35, width / height, 1, 10000);
    var light = new THREE.DirectionalLight(0xffffff, 1.6);
    camera.add(light);
    scene.add(camera);
    var patient = new THREE.Group();
    patient.matrixAutoUpdate = false;
    patient.matrix.set(1, 0, 0, 0, 0, 0, 1, 0, 0, -1, 0, 0, 0, 0, 0, 1);  // LPS -> +Y superior, +Z anterior
    scene.add(patient);

    // keyframes of one cycle: the reference at 0 and 1, each fitted state at its t
    var keys = [{ name: data.reference, t: 0, index: -1 }];
    data.states.forEach(function (s, i) { keys.push({ name: s.name, t: s.t, index: i }); });
    keys.push({ name: data.reference, t: 1, index: -1 });

    var organs = data.organs.map(function (o) {
      var rest = decode(o.rest, Float32Array), faces = decode(o.faces, Uint32Array);
      var states = o.states.map(function (s) {
        return { positions: decode(s.positions, Float32Array), error: decode(s.error, Float32Array),
                 noMotion: decode(s.no_motion_error, Float32Array) };
      });
      var geometry = new THREE.BufferGeometry();
      var position = new THREE.BufferAttribute(new Float32Array(rest), 3);
      var colour = new THREE.BufferAttribute(new Float32Array(rest.length), 3);
      geometry.setAttribute("position", position);
      geometry.setAttribute("color", colour);
      geometry.setIndex(new THREE.BufferAttribute(faces, 1));
      var material = new THREE.MeshLambertMaterial({ color: 0xffffff, vertexColors: true, side: THREE.DoubleSide });
      var mesh = new THREE.Mesh(geometry, material);
      mesh.name = o.name;
      patient.add(mesh);
      return { name: o.name, rgb: o.colour, rest: rest, states: states, mesh: mesh, position: position,
               colour: colour, errorNow: new Float32Array(rest.length / 3) };
    });

    var view = { t: 0, state: data.reference, colour: "organ", playing: false };

    function segment(t) {
      for (var k = 0; k < keys.length - 1; k++) {
        if (t <= keys[k + 1].t) return [keys[k], keys[k + 1], (t - keys[k].t) / Math.max(keys[k + 1].t - keys[k].t, 1e-9)];
      }
      return [keys[keys.length - 1], keys[keys.length - 1], 0];
    }

    function update() {
      var seg = segment(view.t), a = seg[0], b = seg[1], w = seg[2];
      organs.forEach(function (o) {
        var p = o.position.array, n = o.rest.length;
        var pa = a.index < 0 ? o.rest : o.states[a.index].positions;
        var pb = b.index < 0 ? o.rest : o.states[b.index].positions;
        for (var i = 0; i < n; i++) p[i] = (1 - w) * pa[i] + w * pb[i];
        o.position.needsUpdate = true;
        o.mesh.geometry.computeVertexNormals();
        o.mesh.geometry.computeBoundingSphere();
        var c = o.colour.array, m = n / 3;
        var field = view.colour === "error" ? "error" : "noMotion";
        for (var v = 0; v < m; v++) {
          if (view.colour === "organ") { c[3 * v] = o.rgb[0]; c[3 * v + 1] = o.rgb[1]; c[3 * v + 2] = o.rgb[2]; continue; }
          var ea = a.index < 0 ? 0 : o.states[a.index][field][v];
          var eb = b.index < 0 ? 0 : o.states[b.index][field][v];
          var e = (1 - w) * ea + w * eb;
          o.errorNow[v] = e;
          errorColour(e, data.vmax, c, 3 * v);
        }
        o.colour.needsUpdate = true;
      });
      document.getElementById("view-status").textContent = statusText();
    }

    function statusText() {
      var seg = segment(view.t);
      var where = view.playing ? "playing, cycle " + view.t.toFixed(2)
        : (seg[2] < 1e-6 ? seg[0].name : seg[2] > 1 - 1e-6 ? seg[1].name : "cycle " + view.t.toFixed(2));
      var colour = view.colour === "organ" ? "organ colours"
        : (view.colour === "error" ? "fitted error" : "no-motion error") + ", blue 0 to red " + data.vmax.toFixed(1) + " mm";
      return where + "; " + colour;
    }

    // camera: the reference meshes' box, from the front (anterior), a little above
    scene.updateMatrixWorld(true);
    var box = new THREE.Box3().setFromObject(patient);
    var centre = box.getCenter(new THREE.Vector3()), size = box.getSize(new THREE.Vector3()).length();
    var controls = new THREE.OrbitControls(camera, renderer.domElement);
    camera.position.set(centre.x - 0.2 * size, centre.y + 0.3 * size, centre.z + 1.15 * size);
    camera.near = size / 100; camera.far = size * 20; camera.updateProjectionMatrix();
    controls.target.copy(centre);
    controls.update();

    var last = null;
    function frame(now) {
      if (view.playing) {
        if (last !== null) { view.t = (view.t + (now - last) / 1000 / data.cycle_seconds) % 1; update(); }
        last = now;
      } else { last = null; }
      controls.update();
      renderer.render(scene, camera);
      requestAnimationFrame(frame);
    }

    // the controls of the page
    var stateSelect = document.getElementById("view-state");
    keys.slice(0, -1).forEach(function (k) {
      var opt = document.createElement("option");
      opt.value = k.name; opt.textContent = k.name + (k.index < 0 ? " (reference)" : "");
      stateSelect.appendChild(opt);
    });
    var organBoxes = document.getElementById("view-organs");
    organs.forEach(function (o) {
      var label = document.createElement("label"), box = document.createElement("input");
      box.type = "checkbox"; box.checked = true; box.value = o.name;
      box.addEventListener("change", function () { api.setOrganVisible(o.name, box.checked); });
      label.appendChild(box); label.appendChild(document.createTextNode(" " + o.name + " "));
      organBoxes.appendChild(label);
    });
    stateSelect.addEventListener("change", function () { api.setState(stateSelect.value); });
    document.getElementById("view-colour").addEventListener("change", function (e) { api.setColour(e.target.value); });
    var playButton = document.getElementById("view-play");
    playButton.addEventListener("click", function () { if (view.playing) api.pause(); else api.play(); });

    api.setState = function (name) {
      var k = keys.filter(function (k) { return k.name === name; })[0];
      if (!k) throw new Error("no state " + name);
      api.pause(); view.t = k.t; view.state = name; stateSelect.value = name; update(); return api.status();
    };
    api.setColour = function (mode) {
      if (["organ", "error", "no_motion"].indexOf(mode) < 0) throw new Error("no colour mode " + mode);
      view.colour = mode; document.getElementById("view-colour").value = mode; update(); return api.status();
    };
    api.setOrganVisible = function (name, visible) {
      organs.forEach(function (o) { if (o.name === name) o.mesh.visible = !!visible; });
      organBoxes.querySelectorAll("input").forEach(function (b) { if (b.value === name) b.checked = !!visible; });
      return api.status();
    };
    api.play = function () { view.playing = true; playButton.textContent = "pause"; update(); return api.status(); };
    api.pause = function () { view.playing = false; playButton.textContent = "play"; update(); return api.status(); };
    api.setTime = function (t) { api.pause(); view.t = ((t % 1) + 1) % 1; update(); return api.status(); };
    api.status = function () {
      var out = { t: view.t, playing: view.playing, colour: view.colour, text: statusText(), organs: {} };
      organs.forEach(function (o) {
        var p = o.position.array, sum = [0, 0, 0];
        for (var i = 0; i < p.length; i += 3) { sum[0] += p[i]; sum[1] += p[i + 1]; sum[2] += p[i + 2]; }
        var m = p.length / 3;
        out.organs[o.name] = { visible: o.mesh.visible, centroid_mm: [sum[0] / m, sum[1] / m, sum[2] / m],
                               colour0: Array.prototype.slice.call(o.colour.array, 0, 3) };
      });
      return out;
    };

    var params = new URLSearchParams(window.location.search);
    if (params.get("colour")) api.setColour(params.get("colour"));
    if (params.get("state")) api.setState(params.get("state")); else update();
    if (params.get("play") === "1") api.play();
    requestAnimationFrame(frame);
    api.ready = true;
  }

  window.addEventListener("load", function () {
    try { start(); } catch (e) { fail("the 3D view failed: " + e.message); throw e; }
  });
})();
