// Anderson acceleration of a fixed-point iteration, used by the Newton iterations of the
// implicit step and by their backward (implicit_step.cpp, implicit_step_backward.cpp).
#pragma once

#include <Eigen/Dense>
#include <vector>

namespace diffcloth::detail {

// Anderson acceleration (type II, a window of the last `window` iterates) of a fixed-point
// iteration w <- w + f(w), f a preconditioned residual: each call takes the current iterate
// and its f and returns the next iterate, the combination of the window's iterates whose
// residuals cancel best in the least-squares sense.
class Anderson {
 public:
  explicit Anderson(int window) : window_(window) {}
  void next(std::vector<double>& w, const std::vector<double>& f) {
    const Eigen::Map<const Eigen::VectorXd> wv(w.data(), w.size()), fv(f.data(), f.size());
    if (!w_prev_.size()) {
      w_prev_ = wv, f_prev_ = fv;
      for (size_t k = 0; k < w.size(); ++k) w[k] += f[k];
      return;
    }
    dw_.push_back(wv - w_prev_), df_.push_back(fv - f_prev_);
    if (static_cast<int>(dw_.size()) > window_) dw_.erase(dw_.begin()), df_.erase(df_.begin());
    w_prev_ = wv, f_prev_ = fv;
    const int k = static_cast<int>(df_.size());
    Eigen::MatrixXd F(fv.size(), k), W(fv.size(), k);
    for (int j = 0; j < k; ++j) F.col(j) = df_[j], W.col(j) = dw_[j];
    const Eigen::VectorXd gamma = F.colPivHouseholderQr().solve(fv);
    const Eigen::VectorXd out = wv + fv - (W + F) * gamma;
    for (size_t q = 0; q < w.size(); ++q) w[q] = out[q];
  }

 private:
  int window_;
  Eigen::VectorXd w_prev_, f_prev_;
  std::vector<Eigen::VectorXd> dw_, df_;
};

}  // namespace diffcloth::detail
