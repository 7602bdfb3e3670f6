// The examination history, with downloads of the recordings.
//
// Downloads go through fetch (the bearer token is a header, not a cookie), then a blob URL.

export class History {
  constructor(body, detail, api, log) {
    this.body = body;
    this.detail = detail;
    this.api = api; // () => Api
    this.log = log;
  }

  async refresh() {
    let data;
    try {
      data = await this.api().get("/api/examinations");
    } catch (error) {
      this.log(`history: ${error.detail || error}`, "error");
      return;
    }
    const rows = data.examinations.slice().reverse().map((exam) => {
      const tr = document.createElement("tr");
      tr.dataset.examId = String(exam.id);
      const count = (v) => (Array.isArray(v) ? v.length : v ?? "—");
      const started = exam.started ? new Date(exam.started) : null;
      const when = started && !Number.isNaN(started.getTime()) ? started.toLocaleString() : exam.started;
      for (const c of [exam.id, when, exam.state, count(exam.goals), count(exam.results)]) {
        const td = document.createElement("td");
        td.textContent = String(c ?? "—");
        tr.append(td);
      }
      const td = document.createElement("td");
      const details = document.createElement("button");
      details.type = "button";
      details.className = "small";
      details.textContent = "Details";
      details.addEventListener("click", () => this.show(exam.id));
      const download = document.createElement("button");
      download.type = "button";
      download.className = "small download";
      download.textContent = "Download recording";
      download.addEventListener("click", () => this.download(exam.id));
      td.append(details, download);
      tr.append(td);
      return tr;
    });
    if (!rows.length) {
      const tr = document.createElement("tr");
      tr.innerHTML = '<td colspan="6" class="muted">No examinations yet.</td>';
      rows.push(tr);
    }
    this.body.replaceChildren(...rows);
  }

  async show(id) {
    try {
      const exam = await this.api().get(`/api/examinations/${id}`);
      this.detail.textContent = JSON.stringify(exam, null, 2);
      this.detail.hidden = false;
    } catch (error) {
      this.log(`examination ${id}: ${error.detail || error}`, "error");
    }
  }

  async download(id) {
    try {
      const blob = await this.api().download(`/api/examinations/${id}/recording`);
      const url = URL.createObjectURL(blob);
      const a = document.createElement("a");
      a.href = url;
      a.download = `capnav-examination-${id}.mcap`;
      document.body.append(a);
      a.click();
      a.remove();
      setTimeout(() => URL.revokeObjectURL(url), 10000);
    } catch (error) {
      this.log(`recording ${id}: ${error.detail || error}`, "error");
    }
  }
}
