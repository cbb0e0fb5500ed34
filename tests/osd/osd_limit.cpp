// OpenSubdiv 3.5 oracle for pipeline/core/subdivision.py (built and driven by tests/test_subdivision.py and
// benchmarks/bench_subdivision.py).
//
//   g++ -O2 -std=c++14 -o osd_limit osd_limit.cpp -losdCPU
//   osd_limit LEVEL BOUNDARY [MODE [REPEATS]] < input.txt
//
// BOUNDARY: 0 = VTX_BOUNDARY_EDGE_ONLY, 1 = VTX_BOUNDARY_EDGE_AND_CORNER (USD's default, what posable uses).
// Input: "NV NF", NV lines "x y z", NF lines "k i0 .. ik-1" (0-based). Modes ptex and time then read
// "NLOC" and NLOC lines "face u v" (ptex face = control face; all-quad meshes only).
//
// MODE limit (default): uniform refinement to LEVEL (Far default vertex order, full topology in the last level),
//   PrimvarRefiner::Interpolate per level, then PrimvarRefiner::Limit(pos, tan1, tan2), all in double.
//   Prints "NV NF" of level LEVEL, NV lines "v rx ry rz px py pz nx ny nz ax ay az bx by bz" (refined point,
//   limit position, unit normal tan1 x tan2, tan1, tan2), then NF lines "f a b c d".
// MODE ptex: limit stencils (LimitStencilTableFactoryReal<double> on an adaptively refined copy, isolation
//   LEVEL) evaluated at the given locations: NLOC lines "p px py pz nx ny nz" (normal = du x dv, unit).
// MODE time: both evaluations above repeated REPEATS times on the same control points; prints
//   "primvar_seconds S" and "stencil_seconds S" (seconds per evaluation, positions + unit normals included).
#include <opensubdiv/far/primvarRefiner.h>
#include <opensubdiv/far/stencilTable.h>
#include <opensubdiv/far/stencilTableFactory.h>
#include <opensubdiv/far/topologyDescriptor.h>

#include <array>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <vector>

using namespace OpenSubdiv;

namespace {

struct Point {
    double p[3];
    void Clear(void * = 0) { p[0] = p[1] = p[2] = 0.0; }
    void AddWithWeight(Point const &src, double w) {
        p[0] += w * src.p[0];
        p[1] += w * src.p[1];
        p[2] += w * src.p[2];
    }
};

void unitCross(Point const &a, Point const &b, double n[3]) {
    n[0] = a.p[1] * b.p[2] - a.p[2] * b.p[1];
    n[1] = a.p[2] * b.p[0] - a.p[0] * b.p[2];
    n[2] = a.p[0] * b.p[1] - a.p[1] * b.p[0];
    double len = std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
    if (len > 0.0) {
        n[0] /= len; n[1] /= len; n[2] /= len;
    }
}

struct Mesh {
    std::vector<Point> points;
    std::vector<int> counts, indices;
};

bool readMesh(Mesh &m) {
    int nv = 0, nf = 0;
    if (std::scanf("%d %d", &nv, &nf) != 2 || nv <= 0 || nf <= 0) return false;
    m.points.resize(nv);
    for (int i = 0; i < nv; ++i) {
        if (std::scanf("%lf %lf %lf", &m.points[i].p[0], &m.points[i].p[1], &m.points[i].p[2]) != 3) return false;
    }
    m.counts.resize(nf);
    for (int f = 0; f < nf; ++f) {
        if (std::scanf("%d", &m.counts[f]) != 1 || m.counts[f] < 3) return false;
        for (int k = 0; k < m.counts[f]; ++k) {
            int idx = -1;
            if (std::scanf("%d", &idx) != 1 || idx < 0 || idx >= nv) return false;
            m.indices.push_back(idx);
        }
    }
    return true;
}

Far::TopologyRefiner *createRefiner(Mesh const &m, int boundary) {
    Sdc::Options sdc;
    sdc.SetVtxBoundaryInterpolation(boundary ? Sdc::Options::VTX_BOUNDARY_EDGE_AND_CORNER
                                             : Sdc::Options::VTX_BOUNDARY_EDGE_ONLY);
    Far::TopologyDescriptor desc;
    desc.numVertices = (int)m.points.size();
    desc.numFaces = (int)m.counts.size();
    desc.numVertsPerFace = m.counts.data();
    desc.vertIndicesPerFace = m.indices.data();
    typedef Far::TopologyRefinerFactory<Far::TopologyDescriptor> Factory;
    return Factory::Create(desc, Factory::Options(Sdc::SCHEME_CATMARK, sdc));
}

// Uniform refinement + per-level interpolation + limit: fills the last level's refined points and limits.
struct Uniform {
    std::unique_ptr<Far::TopologyRefiner> refiner;
    std::vector<Point> buffer;  // all levels, level 0 first
    std::vector<Point> pos, tan1, tan2;
    int level = 0;

    Uniform(Mesh const &m, int boundary, int lvl) : refiner(createRefiner(m, boundary)), level(lvl) {
        if (level > 0) {
            Far::TopologyRefiner::UniformOptions opts(level);
            opts.fullTopologyInLastLevel = true;
            refiner->RefineUniform(opts);
        }
        buffer.resize(refiner->GetNumVerticesTotal());
        int nLast = refiner->GetLevel(level).GetNumVertices();
        pos.resize(nLast);
        tan1.resize(nLast);
        tan2.resize(nLast);
    }
    Point const *last() const { return &buffer[buffer.size() - refiner->GetLevel(level).GetNumVertices()]; }

    void evaluate(std::vector<Point> const &control) {
        std::copy(control.begin(), control.end(), buffer.begin());
        Far::PrimvarRefinerReal<double> primvar(*refiner);
        Point *src = buffer.data();
        for (int l = 1; l <= level; ++l) {
            Point *dst = src + refiner->GetLevel(l - 1).GetNumVertices();
            primvar.Interpolate(l, src, dst);
            src = dst;
        }
        primvar.Limit(src, pos, tan1, tan2);
    }
};

struct Stencils {
    std::unique_ptr<Far::TopologyRefiner> refiner;
    std::unique_ptr<Far::LimitStencilTableReal<double> const> table;
    std::vector<Point> pos, du, dv;

    Stencils(Mesh const &m, int boundary, int isolation, std::vector<int> const &faces,
             std::vector<double> const &u, std::vector<double> const &v)
        : refiner(createRefiner(m, boundary)) {
        refiner->RefineAdaptive(Far::TopologyRefiner::AdaptiveOptions(isolation));
        typedef Far::LimitStencilTableFactoryReal<double> Factory;
        Factory::LocationArrayVec locations;
        for (size_t i = 0; i < faces.size(); ++i) {
            Factory::LocationArray loc;
            loc.ptexIdx = faces[i];
            loc.numLocations = 1;
            loc.s = &u[i];
            loc.t = &v[i];
            locations.push_back(loc);
        }
        table.reset(Factory::Create(*refiner, locations));
        pos.resize(faces.size());
        du.resize(faces.size());
        dv.resize(faces.size());
    }

    void evaluate(std::vector<Point> const &control) {
        table->UpdateValues(control.data(), pos.data());
        table->UpdateDerivs(control.data(), du.data(), dv.data());
    }
};

bool readLocations(std::vector<int> &faces, std::vector<double> &u, std::vector<double> &v) {
    int n = 0;
    if (std::scanf("%d", &n) != 1 || n <= 0) return false;
    faces.resize(n);
    u.resize(n);
    v.resize(n);
    for (int i = 0; i < n; ++i) {
        if (std::scanf("%d %lf %lf", &faces[i], &u[i], &v[i]) != 3) return false;
    }
    return true;
}

template <class F>
double secondsPerCall(F &&f, int repeats) {
    f();  // warm-up: first-touch of the output buffers
    auto t0 = std::chrono::steady_clock::now();
    for (int r = 0; r < repeats; ++r) f();
    auto t1 = std::chrono::steady_clock::now();
    return std::chrono::duration<double>(t1 - t0).count() / repeats;
}

}  // namespace

int main(int argc, char **argv) {
    if (argc < 3) {
        std::fprintf(stderr, "usage: osd_limit LEVEL BOUNDARY [limit|ptex|time [REPEATS]] < mesh.txt\n");
        return 2;
    }
    int level = std::atoi(argv[1]);
    int boundary = std::atoi(argv[2]);
    const char *mode = argc > 3 ? argv[3] : "limit";
    int repeats = argc > 4 ? std::atoi(argv[4]) : 100;
    if (level < 0 || level > 10 || repeats <= 0) {
        std::fprintf(stderr, "osd_limit: bad LEVEL or REPEATS\n");
        return 2;
    }
    Mesh mesh;
    if (!readMesh(mesh)) {
        std::fprintf(stderr, "osd_limit: malformed mesh on stdin\n");
        return 2;
    }

    if (std::strcmp(mode, "limit") == 0) {
        Uniform uni(mesh, boundary, level);
        uni.evaluate(mesh.points);
        Far::TopologyLevel const &last = uni.refiner->GetLevel(level);
        std::printf("%d %d\n", last.GetNumVertices(), last.GetNumFaces());
        Point const *refined = uni.last();
        for (int i = 0; i < last.GetNumVertices(); ++i) {
            double n[3];
            unitCross(uni.tan1[i], uni.tan2[i], n);
            std::printf("v %.17g %.17g %.17g %.17g %.17g %.17g %.17g %.17g %.17g %.17g %.17g %.17g %.17g %.17g %.17g\n",
                        refined[i].p[0], refined[i].p[1], refined[i].p[2], uni.pos[i].p[0], uni.pos[i].p[1],
                        uni.pos[i].p[2], n[0], n[1], n[2], uni.tan1[i].p[0], uni.tan1[i].p[1], uni.tan1[i].p[2],
                        uni.tan2[i].p[0], uni.tan2[i].p[1], uni.tan2[i].p[2]);
        }
        for (int f = 0; f < last.GetNumFaces(); ++f) {
            Far::ConstIndexArray fv = last.GetFaceVertices(f);
            std::printf("f");
            for (int k = 0; k < fv.size(); ++k) std::printf(" %d", fv[k]);
            std::printf("\n");
        }
        return 0;
    }

    std::vector<int> faces;
    std::vector<double> u, v;
    if (!readLocations(faces, u, v)) {
        std::fprintf(stderr, "osd_limit: malformed locations on stdin\n");
        return 2;
    }
    if (std::strcmp(mode, "ptex") == 0) {
        Stencils st(mesh, boundary, level, faces, u, v);
        st.evaluate(mesh.points);
        for (size_t i = 0; i < faces.size(); ++i) {
            double n[3];
            unitCross(st.du[i], st.dv[i], n);
            std::printf("p %.17g %.17g %.17g %.17g %.17g %.17g\n", st.pos[i].p[0], st.pos[i].p[1], st.pos[i].p[2],
                        n[0], n[1], n[2]);
        }
        return 0;
    }
    if (std::strcmp(mode, "time") == 0) {
        Uniform uni(mesh, boundary, level);
        std::vector<std::array<double, 3>> normals(uni.pos.size());
        double tPrimvar = secondsPerCall([&] {
            uni.evaluate(mesh.points);
            for (size_t i = 0; i < uni.pos.size(); ++i) unitCross(uni.tan1[i], uni.tan2[i], normals[i].data());
        }, repeats);
        normals.resize(faces.size());
        Stencils st(mesh, boundary, level, faces, u, v);
        double tStencil = secondsPerCall([&] {
            st.evaluate(mesh.points);
            for (size_t i = 0; i < faces.size(); ++i) unitCross(st.du[i], st.dv[i], normals[i].data());
        }, repeats);
        std::printf("n_points %zu\nprimvar_seconds %.9g\nstencil_seconds %.9g\n", faces.size(), tPrimvar, tStencil);
        return 0;
    }
    std::fprintf(stderr, "osd_limit: unknown MODE %s\n", mode);
    return 2;
}
