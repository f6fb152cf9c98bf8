"""Regenerate the thesis reference tables: python extract.py PATH/TO/thesis.txt (writes next to this file)."""
import csv, json, re
import sys
THESIS = sys.argv[1] if len(sys.argv) > 1 else "reference/thesis.txt"
L = open(THESIS, encoding="utf-8").read().split("\n")
SPEEDS = [2,10,20,30,40,50,60,70,80]
import os
out = os.path.dirname(os.path.abspath(__file__)) + "/"
AN = json.load(open(out + "analyzers.json", encoding="utf-8"))  # the analyzer of each table (data)
sources = {}
def num(s):
    return float(s.strip())
def grid(caption_line, with_mass):
    """Parse a 16-layout x 9-speed table after the caption line (1-based)."""
    i = caption_line  # 0-based index of line after caption
    rows = []
    first = last = None
    while len(rows) < 144:
        parts = L[i].split("\t")
        if parts and re.fullmatch(r"\d+", parts[0].strip() or "x") and len(parts) >= 10:
            lay = int(parts[0]); vals = [num(p) for p in parts[1:10]]
            masses = [None]*9
            if with_mass:
                mp = [p.strip() for p in L[i+1].split("\t")][1:10]
                masses = [float(re.fullmatch(r"M=(\d+) t", m).group(1)) for m in mp]
            for v, x, m in zip(SPEEDS, vals, masses):
                rows.append((lay, v, x, m, i+1))
            first = first or i+1; last = i+1 + (1 if with_mass else 0)
            if len(rows) // 9 == 16: break
        i += 1
    rows = [r for r in rows]
    assert len(rows) == 144, len(rows)
    return rows, first, last
def cap_index(prefix):
    for k, s in enumerate(L):
        if s.startswith(prefix): return k
    raise KeyError(prefix)
specs = [(tab, AN[tab], metric, snr, wm) for tab, metric, snr, wm in (
    ("3.4","E_mv",8,False),("3.5","E_Mv_max",8,True),("3.6","E_mv",4,False),
    ("3.8","E_mv",8,False),("3.9","E_Mv_max",8,True),("3.10","E_mv",4,False),
    ("3.11","E_Mv_max",4,True))]
for tab, an, metric, snr, wm in specs:
    k = cap_index(f"Table {tab}:")
    rows, a, b = grid(k+1, wm)
    fn = f"tab{tab.replace('.','_')}.csv"
    with open(out+fn, "w", newline="") as f:
        w = csv.writer(f); w.writerow(["layout","speed_mps","value_pct"] + (["mass_t"] if wm else []) + ["thesis_line"])
        for lay, v, x, m, ln in rows:
            w.writerow([f"L{lay}", v, x] + ([int(m)] if wm else []) + [ln])
    sources[fn] = {"table": tab, "caption": L[k].split(":",1)[1].strip(), "analyzer": an, "metric": metric,
                   "snr_db": snr, "thesis_lines": [k+1, b], "unit": "%"}
# Tab 3.7: layout 6 crossing times
k = cap_index("Table 3.7:")
rows = []
blk = 0
i = k+1
while i < k+20:
    parts = [p.strip() for p in L[i].split("\t")]
    if parts[0] in ("4","8") and len(parts) >= 11:
        metric = "E_mTimax" if blk < 2 else "E_MTimax_max"
        vals = [num(p) for p in parts[2:11]]
        masses = [None]*9
        if metric == "E_MTimax_max":
            mp = [p.strip() for p in L[i+1].split("\t")][2:11]
            masses = [int(re.fullmatch(r"M=(\d+) t", m).group(1)) for m in mp]
        for v, x, m in zip(SPEEDS, vals, masses):
            rows.append(("L6", int(parts[0]), metric, v, x, m, i+1))
        blk += 1
    i += 1
assert len(rows) == 36, len(rows)
with open(out+"tab3_7.csv","w",newline="") as f:
    w = csv.writer(f); w.writerow(["layout","snr_db","metric","speed_mps","value_pct","mass_t","thesis_line"])
    for r in rows: w.writerow(["" if x is None else x for x in r])
sources["tab3_7.csv"] = {"table":"3.7","caption":L[k].split(":",1)[1].strip(),"analyzer":AN["3.7"],
   "metric":"E_mTimax / E_MTimax_max","thesis_lines":[k+1, rows[-1][-1]+1],"unit":"%"}
# Tab 3.12/3.13 timings
for tab, an in (("3.12",AN["3.12"]),("3.13",AN["3.13"])):
    k = cap_index(f"Table {tab}:"); rows=[]
    for i in range(k+1, k+8):
        m = re.match(r"Layout(\d+) \((\d)\)\t([\d.]+)\t([\d.]+)\t([\d.]+)", L[i])
        if m: rows.append((f"L{m.group(1)}", int(m.group(2)), float(m.group(3)), float(m.group(4)), float(m.group(5)), i+1))
    assert len(rows)==4
    fn=f"tab{tab.replace('.','_')}.csv"
    with open(out+fn,"w",newline="") as f:
        w=csv.writer(f); w.writerow(["layout","n_sleepers","total_s","crossing_times_speed_s","detection_s","thesis_line"])
        for r in rows: w.writerow(r)
    sources[fn]={"table":tab,"caption":L[k].split(":",1)[1].strip(),"analyzer":an,"metric":"time",
                 "thesis_lines":[k+1,rows[-1][-1]],"unit":"s","machine":"Intel Core i7-4700HQ 2.4 GHz, MATLAB"}
k = cap_index("Table 3.14:")
rows=[]
for i in range(k+1,k+8):
    m = re.match(r".*T_\{(alg|axle|TiV)_\{" + AN["3.14"][0].upper() + r"\}\}.*\t\(([\d.]+) ÷ ([\d.]+)\)", L[i])
    if m: rows.append((m.group(1), float(m.group(2)), float(m.group(3)), i+1))
assert len(rows)==3, rows
with open(out+"tab3_14.csv","w",newline="") as f:
    w=csv.writer(f); w.writerow(["task","ratio_min","ratio_max","thesis_line"])
    names={"alg":"total","axle":"detection","TiV":"crossing_times_speed"}
    for r in rows: w.writerow([names[r[0]],r[1],r[2],r[3]])
sources["tab3_14.csv"]={"table":"3.14","caption":L[k].split(":",1)[1].strip(),"metric":"time ratio " + "/".join(a.upper() for a in AN["3.14"]),
   "thesis_lines":[k+1,rows[-1][-1]],"unit":"1","notes":"T_alg: whole algorithm, T_axle: train detection, T_TiV: crossing times & speed"}
# Tab 6.2
k = cap_index("Table 6.2:"); rows=[]; wheel=None
for i in range(k+1, k+40):
    parts=[p.strip() for p in L[i].split("\t")]
    if len(parts) >= 5 and re.fullmatch(r"\d+", parts[0]):
        if parts[1]:
            wheel = re.search(r"N\}_\{([RL]\d)\}", parts[1]).group(1)
        rows.append((int(parts[0]), wheel, float(parts[2]), float(parts[4].rstrip("%")), i+1))
assert len(rows)==32, len(rows)
with open(out+"tab6_2.csv","w",newline="") as f:
    w=csv.writer(f); w.writerow(["lowpass_hz","wheel","rail","axle","estimate_kN","error_pct","thesis_line"])
    for fn_, wh, kn, e, ln in rows:
        w.writerow([fn_, wh, "right" if wh[0]=="R" else "left", int(wh[1]), kn, e, ln])
sources["tab6_2.csv"]={"table":"6.2","caption":L[k].split(":",1)[1].strip(),"analyzer":AN["6.2"],"metric":"e (per wheel)",
  "speed_mps":40,"mass_t":50,"thesis_lines":[k+1,rows[-1][-1]],"unit":"kN / %",
  "notes":"errors printed without sign; thesis layout of ch. 6: sleepers at x = 33, 34.2, 38.4 m (sleepers 56, 58, 65)"}
for tab, key in (("6.4","xb_m"),("6.5","yb_m")):
    k = cap_index(f"Table {tab}:"); rows=[]
    for i in range(k+1, k+12):
        m = re.match(r"\$([XY])_b = \+?([\d.]+)\$?.*?\t(?:e_\{\\max\}\^\{sim\}\t|\t)?(.*)", L[i])
        if m and m.group(1) == key[0].upper():
            vals=[float(x.strip().rstrip("%").strip()) for x in m.group(3).split("\t") if x.strip()]
            assert len(vals)==4, (L[i], vals)
            for v, x in zip((10,20,30,40), vals): rows.append((float(m.group(2)), v, x, i+1))
    fn=f"tab{tab.replace('.','_')}.csv"
    with open(out+fn,"w",newline="") as f:
        w=csv.writer(f); w.writerow([key,"speed_mps","e_max_pct","thesis_line"])
        for r in rows: w.writerow(r)
    sources[fn]={"table":tab,"caption":L[k].split(":",1)[1].strip(),"analyzer":AN[tab],"metric":"e_max","mass_t":10,
       "lowpass_hz":20,"thesis_lines":[k+1,rows[-1][-1]],"unit":"%"}
sources["_about"] = {"source": "reference/thesis.txt (the thesis text shipped with the project spec); "
   "thesis_lines are 1-based line numbers in that file (the text has no page numbers)",
   "layout_note": "Tab. 3.2 prints Layout 9 as [53 64 65 66]; railrec uses [63 64 65 66] (SPEC.md)",
   "sign_note": "the thesis defines errors as absolute values (eq. 3.1) yet prints some negative cells; "
                "comparisons use the magnitude of the thesis value"}
json.dump(sources, open(out+"sources.json","w"), indent=1)
print(len(sources))
