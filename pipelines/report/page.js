// The gallery filter: show the samples of the chosen maneuver and split (no library).
(function () {
  "use strict";
  var maneuver = document.getElementById("filter-maneuver");
  var split = document.getElementById("filter-split");
  var count = document.getElementById("gallery-count");
  if (!maneuver || !split) { return; }
  var items = Array.prototype.slice.call(document.querySelectorAll("#gallery figure"));
  function apply() {
    var shown = 0;
    items.forEach(function (item) {
      var ok = (maneuver.value === "all" || item.dataset.maneuver === maneuver.value) &&
               (split.value === "all" || item.dataset.split === split.value);
      item.classList.toggle("hidden", !ok);
      if (ok) { shown += 1; }
    });
    count.textContent = shown + " of " + items.length + " samples shown";
  }
  maneuver.addEventListener("change", apply);
  split.addEventListener("change", apply);
  apply();
}());
